$schema: "https://json-schema.org/draft/2020-12/schema"
description: KidMesh workflow configuration (config.yaml)
type: object
additionalProperties: false
required: [results, patients, demo, preprocess, reconstruct, mesh, physics, sweeps, pyeloplasty, uncertainty]
properties:
  # Folders go unquoted into every rule's command and into the report's comma-separated sweep
  # entries: letters, digits and _ . - + @ /, and not the file-system root.
  results: {type: string, pattern: "^[A-Za-z0-9_.@+/-]*[A-Za-z0-9_.@+-][A-Za-z0-9_.@+/-]*$"}
  patients: {type: string, pattern: "^[^\\x00-\\x1f]*$"}
  demo:
    type: object
    additionalProperties: false
    required: [out, patients, seed, size, voxel_mm, snr]
    properties:
      out: {type: string, pattern: "^[A-Za-z0-9_.@+/-]*[A-Za-z0-9_.@+-][A-Za-z0-9_.@+/-]*$"}
      patients: {type: integer, minimum: 1, maximum: 1000}
      seed: {type: integer, minimum: 0}
      size: {type: integer, minimum: 32, maximum: 512}
      voxel_mm: {type: number, exclusiveMinimum: 0, maximum: 10}
      snr: {type: number, exclusiveMinimum: 0}
  preprocess:
    type: object
    additionalProperties: false
    required: [spacing_mm, size]
    properties:
      spacing_mm: {type: number, exclusiveMinimum: 0, maximum: 10}
      size: {type: integer, minimum: 16, maximum: 512}
  reconstruct:
    type: object
    additionalProperties: false
    required: [method, weights, device, locator, locator_weights, classical_spacing_mm, classical_size]
    properties:
      method: {enum: [kidmesh, classical]}
      weights: {type: string}
      device: {enum: [auto, cpu, cuda]}
      locator: {enum: [auto, rules, learned]}
      locator_weights: {type: string}
      classical_spacing_mm: {type: number, exclusiveMinimum: 0, maximum: 10}
      classical_size: {type: integer, minimum: 16, maximum: 512}
  mesh:
    type: object
    additionalProperties: false
    required: [edge_mm, single_inlet, extension_radii]
    properties:
      edge_mm: {type: number, minimum: 0.01, maximum: 20}   # `kidmesh mesh` takes 0.01-50 mm
      single_inlet: {type: boolean}
      extension_radii: {type: number, minimum: 0, maximum: 20}
  physics:
    type: object
    additionalProperties: false
    required: [model, viscosity_Pa_s, density_kg_m3, flow_rate_mL_min]
    properties:
      model: {enum: [stokes, navier-stokes]}
      viscosity_Pa_s: {type: number, exclusiveMinimum: 0, maximum: 10}
      density_kg_m3: {type: number, exclusiveMinimum: 0, maximum: 5000}
      flow_rate_mL_min: {type: number, exclusiveMinimum: 0, maximum: 1000}
  sweeps:
    type: object
    additionalProperties: false
    required: [viscosity_Pa_s, flow_rate_mL_min, mesh_edge_mm, flow_model]
    properties:
      # Each sweep adds its values to the base value of physics / mesh (the same bounds); an
      # empty list or the base value alone runs the base case only, and the report says so.
      viscosity_Pa_s: {type: array, items: {type: number, exclusiveMinimum: 0, maximum: 10}, uniqueItems: true}
      flow_rate_mL_min: {type: array, items: {type: number, exclusiveMinimum: 0, maximum: 1000}, uniqueItems: true}
      mesh_edge_mm: {type: array, items: {type: number, minimum: 0.01, maximum: 20}, uniqueItems: true}
      flow_model: {enum: [stokes, navier-stokes]}
  pyeloplasty:
    # The virtual post-operative stage (`kidmesh pyeloplasty`); radius_mm 0 is the command's default
    # target (the ureter below the narrowing); reduce_pelvis has the command's bounds.
    type: object
    additionalProperties: false
    required: [virtual, radius_mm, reduce_pelvis]
    properties:
      virtual: {type: boolean}
      radius_mm: {type: number, minimum: 0, maximum: 50}
      reduce_pelvis: {type: number, minimum: 0, maximum: 0.5}
  uncertainty:
    # The band of `kidmesh uncertainty` on every stage; samples 0 turns it off; the bounds are the command's.
    type: object
    additionalProperties: false
    required: [samples, sigma_mm, edge_mm, seed]
    properties:
      samples: {type: integer, minimum: 0, maximum: 200}
      sigma_mm: {type: number, minimum: 0, maximum: 5}
      edge_mm: {type: number, anyOf: [{const: 0}, {minimum: 0.05, maximum: 20}]}   # 0: move the base mesh
      seed: {type: integer, minimum: 0, maximum: 4294967295}
