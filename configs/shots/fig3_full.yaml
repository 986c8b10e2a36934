# Seed Fig. 3 at the paper's size (Table 2): water injected from the side.
# 135 x 135 = 18,225 cloth nodes (Table 2: 18,199, +0.14 %). The nozzle (radius 0.1 m,
# 367 particles per layer at 1 cm spacing, 2.5 m/s) emits 1104 layers = 405,168 particles
# (Table 2: 405,224 = 74^3, -0.014 %) over 4.416 s. Frame = 1/30 s, 20 substeps.
shot:
  name: fig3_full
  fps: 30
  frame_start: 1001
  frame_end: 1180
  substeps: 20
  device: auto
liquid:
  particle_radius: 0.005
  capacity: 450000
  domain: {min: [-2.0, -0.3, -2.0], max: [2.0, 2.5, 2.5]}
sources:
  - {type: nozzle, name: jet, origin: [0.0, 0.9, -0.8], direction: [0, 0.15, 1], radius: 0.1, speed: 2.5,
     start_time: 0.0, stop_time: 4.414}
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 4.0}
cloths:
  - name: curtain
    grid: {size: [1.35, 1.35], resolution: [135, 135], center: [0.0, 1.0, 0.0], orientation: vertical}
    pins: {corners: [x0y0, x1y0]}
    material: {areal_density: 0.2, thickness: 0.004, porosity: 0.6}
