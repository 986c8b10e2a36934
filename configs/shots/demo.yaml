# Demo shot: the seed's Fig. 1 at a small size — a ball of water falls on a cloth
# hammock pinned at its four corners; the cloth catches and absorbs it, sags with the wet
# weight, the wet spot spreads and drips fall from the over-saturated centre onto the floor.
# The hammock hangs still for 0.25 s before the ball (2.1 kg, r0 = 8 mm) appears 13 cm above
# it; the two-way coupling is stabilised by the added mass (docs/wet_cloth.md), so a 54 g
# cloth can catch 2 kg of water. 16 substeps keep dt within the CFL limit at impact.
shot:
  name: demo
  fps: 24
  frame_start: 1001
  frame_end: 1048
  substeps: 16
world:
  up_axis: Y
  gravity: [0.0, -9.81, 0.0]
liquid:
  particle_radius: 0.008
  capacity: 20000
  domain: {min: [-2.0, -0.2, -2.0], max: [2.0, 2.0, 2.0]}
sources:
  - type: sphere
    name: water_ball
    center: [0.0, 0.62, 0.0]
    radius: 0.08
    velocity: [0.0, 0.0, 0.0]
    start_time: 0.25
colliders:
  - type: plane
    name: floor
    point: [0.0, 0.0, 0.0]
    normal: [0.0, 1.0, 0.0]
    size: 4.0
porous:
  k_a: 1.0
cloths:
  - name: hammock
    grid: {size: [0.6, 0.6], resolution: [25, 25], center: [0.0, 0.45, 0.0]}
    pins: {corners: [x0y0, x1y0, x0y1, x1y1]}
    material:
      areal_density: 0.15
      stretch_stiffness: 1000.0
      damping: 2.0
      thickness: 0.004
      porosity: 0.15
