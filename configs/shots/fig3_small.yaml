# Seed Fig. 3, CI size: water injected from the side into a hanging curtain.
shot:
  name: fig3_small
  fps: 24
  frame_start: 1001
  frame_end: 1048
  substeps: 10
liquid:
  particle_radius: 0.008
  capacity: 20000
  domain: {min: [-1.0, -0.2, -1.0], max: [1.0, 2.0, 1.0]}
sources:
  - {type: nozzle, name: jet, origin: [0.0, 0.5, -0.4], direction: [0, 0.2, 1], radius: 0.04, speed: 2.0,
     start_time: 0.0, stop_time: 1.0}
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 1.6}
cloths:
  - name: curtain
    grid: {size: [0.6, 0.6], resolution: [25, 25], center: [0.0, 0.65, 0.0], orientation: vertical}
    pins: {corners: [x0y0, x1y0]}
    material: {areal_density: 0.15, thickness: 0.004, porosity: 0.6}
