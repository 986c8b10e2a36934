# Seed Fig. 3 at the paper's size (Table 2): water injected from the side into a hanging cloth.
# 135 x 135 = 18,225 cloth nodes (Table 2: 18,199, +0.14 %); 74^3 = 405,224 liquid particles
# (Table 2's count is a cube, so the water enters as one 74^3 block thrown sideways at the
# curtain; configs/shots/fig3_small.yaml uses a nozzle stream instead). Frame = 1/30 s,
# 20 substeps (dt = 1.67 ms; CFL 0.4 at ~3.5 m/s with 1 cm spacing is 1.1 ms at the very
# peak of the impact, which the DFSPH solve absorbs; 24 substeps if splashes get stiffer).
# The curtain hangs from its whole top row (a rod): pinned at two corners only, 0.36 kg of
# cloth cannot hold 405 kg of water at 3 m/s and its edges tear past 4x their rest length.
shot:
  name: fig3_full
  fps: 30
  frame_start: 1001
  frame_end: 1120
  substeps: 20
  device: auto
liquid:
  particle_radius: 0.005
  capacity: 450000
  domain: {min: [-2.0, -0.3, -2.0], max: [2.0, 2.5, 2.5]}
sources:
  - {type: box, name: water_block, lower: [-0.37, 0.3, -1.3], upper: [0.37, 1.04, -0.56], velocity: [0.0, 0.5, 3.0]}
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 4.0}
cloths:
  - name: curtain
    grid: {size: [1.35, 1.35], resolution: [135, 135], center: [0.0, 1.0, 0.0], orientation: vertical}
    pins: {edges: [y0]}
    material: {areal_density: 0.2, thickness: 0.004, porosity: 0.6}
