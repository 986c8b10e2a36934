# Seed Fig. 2 at the paper's size (Table 2): cloth falls on a sphere, then water falls on it.
# 121 x 121 = 14,641 nodes (Table 2: 14,569, +0.5 %), 42^3 = 74,088 particles, frame 1/30 s.
shot:
  name: fig2_full
  fps: 30
  frame_start: 1001
  frame_end: 1120
  substeps: 20
  device: auto
liquid:
  particle_radius: 0.005
  capacity: 120000
  domain: {min: [-1.5, -0.3, -1.5], max: [1.5, 2.5, 1.5]}
sources:
  - {type: box, name: water_block, lower: [-0.21, 1.0, -0.21], upper: [0.21, 1.42, 0.21], start_time: 1.5}
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 3.0}
  - {type: sphere, name: ball, center: [0.0, 0.35, 0.0], radius: 0.35}
cloths:
  - name: cloth
    grid: {size: [1.2, 1.2], resolution: [121, 121], center: [0.0, 0.85, 0.0]}
    material: {areal_density: 0.2, thickness: 0.004, porosity: 0.6}
