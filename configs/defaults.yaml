# wick studio defaults: the lowest config layer (defaults < shot file < --set overrides).
# Lengths in metres, times in seconds from the shot's first frame, vectors in world.up_axis.
shot:
  fps: 24
  frame_start: 1001
  frame_end: 1048
  substeps: 8
  device: auto
  seed: 0
world:
  up_axis: Y
  gravity: [0.0, -9.81, 0.0]
  meters_per_unit: 1.0
liquid:
  particle_radius: 0.005
  rest_density: 1000.0
  density_tolerance: 0.001      # 0.1 % average density error
  divergence_tolerance: 0.001   # 0.1 % per step
  min_density_iterations: 2
  max_density_iterations: 100
  min_divergence_iterations: 1
  max_divergence_iterations: 100
  viscosity: 0.01               # seed k^v (XSPH)
  surface_tension: 0.05
  adhesion: 0.05
  capacity: 100000
  mass_min_ratio: 0.1
  mass_max_ratio: 1.0
cloth_solver:
  pd_iterations: 20
  chebyshev_rho: 0.9
  jacobi_omega: 0.66
  strain_limit_iterations: 16
collision:
  self_collision: true
  ccd: true
  iterations: 4
porous:                         # seed constants
  enabled: true
  k_p: 16.8
  k_a: 0.5
  k_d: 0.1
  s_max: 1.18
  cone_angle_deg: 80.0
  eta_d: 0.01
coupling:                       # two-way liquid-cloth coupling (docs/wet_cloth.md)
  added_mass: true              # cloth nodes move with the liquid attached to them
  tangential: 1.0               # 1 = attached liquid follows the cloth in every direction
  attach_depth: 2.0             # x particle_radius: fully attached liquid layer
  ccd_impulse: true             # CCD-stopped particles push the cloth
cloth_adhesion:                 # wet cohesion (docs/wet_cohesion.md)
  enabled: true
  max_pressure: 50.0            # Pa, soaked cloth
  contact_distance: 0.002       # m, gap beyond the collision thickness
  release_distance: 0.006       # m
  saturation_threshold: 0.1
  cloth_cloth: true
  cloth_collider: true
  friction_dry: null            # null = each cloth's material.friction
  friction_wet: 0.8
  normal_cosine: 0.7
output:
  usd: true
  states: true
  vdb:
    enabled: auto
    voxel_size: 0.01
    band_width: 3.0
  checkpoint_every: 10
  keep_checkpoints: 3
