# Seed Fig. 1 at the paper's size (Table 2): water falling on cloth.
# 121 x 121 = 14,641 cloth nodes (Table 2: 14,569, +0.5 %), 42^3 = 74,088 liquid particles.
# Frame = 1/30 s. 16 substeps (dt = 2.08 ms), the fewest of those compared (12, 16, 20) that keep
# the shot: at 16 against 20
# substeps the whole shot (frames 1-90, H200, twenty-first session, docs/performance.md) keeps
# the absorbed mass within 1.0 % of its final 8.7 kg in every frame (8.728 against 8.689 kg at
# frame 90), the hammock's lowest node within 0.8 cm after frame 20 (2.8 cm in the impact
# frame), no cloth self-intersection, the density error under 0.1 % in every substep; 17 %
# faster. 12 substeps do not (CPU, frames 10-15 from one state: 3 cm more sag, 10 % less absorbed
# at frame 13, 6.3 divergence and 10.0 density iterations per substep against 3.7 and 6.8;
# docs/bench/2f4ddaa-cpu-fig1-compliant-pores-12-substeps.txt). CFL 0.62 at the 3.0 m/s landing with 1 cm particle
# spacing: the liquid's CFL warning (cfl_number 0.4) fires once, in the free fall (frame 6, 1.96 m/s).
# After the impact (frame 10) about 1,000 particles near the cloth move at 5-14 m/s: the
# flat block's sideways jets (the same block on the rigid floor throws them at up to 18 m/s).
# The cloth under the block is kicked to about 10-13 m/s with the compliant pores, the default
# (28 m/s with coupling.compliant_pores: false; docs/wet_cloth.md "Limits",
# docs/performance.md, twentieth session). The warning fires once per run, so it says nothing
# of frame 10.
shot:
  name: fig1_full
  fps: 30
  frame_start: 1001
  frame_end: 1090
  substeps: 16
  device: auto
liquid:
  particle_radius: 0.005
  capacity: 120000
  # collider and pore neighbours per particle: at most 25 in frames 10-22 (the impact and the
  # pool forming in the hammock; CPU run, seventh session), so 32 instead of the default 48:
  # 7.7 MB (4 B x 16 x capacity) less GPU memory; a particle with more warns, naming this key
  max_boundary_neighbors: 32
  domain: {min: [-1.5, -0.3, -1.5], max: [1.5, 2.0, 1.5]}
sources:
  - {type: box, name: water_block, lower: [-0.21, 0.75, -0.21], upper: [0.21, 1.17, 0.21]}
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 3.0}
cloths:
  - name: cloth
    grid: {size: [1.2, 1.2], resolution: [121, 121], center: [0.0, 0.6, 0.0]}
    pins: {corners: [x0y0, x1y0, x0y1, x1y1]}
    material: {areal_density: 0.2, thickness: 0.004, porosity: 0.6}
