# Seed Fig. 2, CI size: a cloth falls onto a sphere and drapes, then water falls on it.
shot:
  name: fig2_small
  fps: 24
  frame_start: 1001
  frame_end: 1060
  substeps: 10
liquid:
  particle_radius: 0.008
  capacity: 20000
  domain: {min: [-1.0, -0.2, -1.0], max: [1.0, 2.0, 1.0]}
sources:
  - {type: sphere, name: water_ball, center: [0.0, 0.65, 0.0], radius: 0.07, start_time: 1.0}  # 13 cm above the drape: ~1.6 m/s, within the CFL limit of 10 substeps
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 1.6}
  - {type: sphere, name: ball, center: [0.0, 0.25, 0.0], radius: 0.2}
cloths:
  - name: drape
    grid: {size: [0.6, 0.6], resolution: [25, 25], center: [0.0, 0.55, 0.0]}
    material: {areal_density: 0.15, thickness: 0.004, porosity: 0.6}
