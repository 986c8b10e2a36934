# A towel delivered as USD (centimetres, Z-up, corner pins in primvars:wick:pin) drapes over a
# USD stool that slides sideways (time-sampled transform), then a splash of water hits it.
# Shows the USD ingest path: units and up axis are converted once on read and written back
# in the output units below.
shot: {name: usd_drape, fps: 24, frame_start: 1001, frame_end: 1048, substeps: 10}
world: {up_axis: Y, meters_per_unit: 0.01}   # caches in centimetres, Y-up
liquid:
  particle_radius: 0.008
  capacity: 20000
  domain: {min: [-1.5, -0.3, -1.5], max: [1.5, 2.0, 1.5]}
sources:
  - {type: sphere, name: splash, center: [0.0, 0.95, 0.1], radius: 0.05, velocity: [0.0, -1.0, 0.0], start_time: 0.8}
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 3.0}
  - {type: usd, name: stool, file: assets/stool.usda, prim: /Stool/Seat}
cloths:
  - name: towel
    usd: {file: assets/towel.usda, prim: /Towel/Geom}
    pins: {primvar: "wick:pin"}
    material: {thickness: 0.004, porosity: 0.6}
