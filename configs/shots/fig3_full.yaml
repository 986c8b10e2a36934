# Seed Fig. 3 at the paper's size (Table 2): water injected from the side into a hanging cloth.
# 135 x 135 = 18,225 cloth nodes (Table 2: 18,199, +0.14 %). The liquid is a jet (seed caption:
# "injected from the side"): a nozzle of radius 0.2155 m, 1,460 particles per layer on a square
# lattice at 1 cm spacing, 3 m/s for 0.9267 s = 278 layers = 405,880 particles of 1 g (Table 2:
# 405,224 = 74^3, +0.16 %; 0.406 m^3 of water, the seed's 74^3 block); the jet reaches the curtain
# at frame 8 and is all in by frame 28. Until the fourteenth session the nozzle was 0.2 m wide,
# with 1,459 lighter particles per layer on a hexagonal disc (0.351 m^3), and without a barrel:
# its stream broke up at the nozzle into spray at up to 2.5x the nozzle speed.
# A 74^3 block thrown at the curtain instead (the first reading) is unstable at this size:
# 405 kg arriving at once on 0.36 kg of cloth drives the partitioned coupling to liquid
# speeds of 38 m/s, then 80 m/s, within two frames of the impact (CPU run, second session).
# The curtain hangs from its whole top row (a rod): pinned at two corners only, its edges
# tear past 4x their rest length. Frame = 1/30 s, 20 substeps (dt = 1.67 ms; CFL 0.4 at
# 3 m/s with 1 cm spacing is 1.3 ms: the DFSPH solve absorbs it).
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
  domain: {min: [-1.8, -0.3, -1.8], max: [1.8, 3.5, 1.8]}
sources:
  - {type: nozzle, name: jet, origin: [0.0, 0.62, -0.8], direction: [0.0, 0.17, 1.0], radius: 0.2155, speed: 3.0,
     start_time: 0.0, stop_time: 0.926667}
colliders:
  # a pond 3 m x 3 m with 0.6 m walls keeps the 0.406 m^3 of water in the shot (4.5 cm deep once
  # settled), on a floor that reaches the domain's edge so what splashes over a wall stays in
  # the shot. On an open 4 m floor the water ran off the edge and left the domain from frame
  # ~30; over 0.25 m walls 28 % of it had left by frame 31 (GPU run, b50a760). The impact is
  # lively (docs/wet_cloth.md, heavy impacts): at r0 = 1 cm on the CPU, splashes reach 2.4 m
  # and 1.3 % of the particles cross 0.6 m walls by frame 22.
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 3.6}
  - {type: box, name: wall_x0, center: [-1.52, 0.3, 0.0], half_extents: [0.02, 0.3, 1.54]}
  - {type: box, name: wall_x1, center: [1.52, 0.3, 0.0], half_extents: [0.02, 0.3, 1.54]}
  - {type: box, name: wall_z0, center: [0.0, 0.3, -1.52], half_extents: [1.5, 0.3, 0.02]}
  - {type: box, name: wall_z1, center: [0.0, 0.3, 1.52], half_extents: [1.5, 0.3, 0.02]}
cloths:
  - name: curtain
    grid: {size: [1.35, 1.35], resolution: [135, 135], center: [0.0, 1.0, 0.0], orientation: vertical}
    pins: {edges: [y0]}
    material: {areal_density: 0.2, thickness: 0.004, porosity: 0.6}
