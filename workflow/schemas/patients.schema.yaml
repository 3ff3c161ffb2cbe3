$schema: "https://json-schema.org/draft/2020-12/schema"
description: One row of the patients sheet (patients.tsv); empty optional cells are absent.
type: object
required: [patient, stage, image]
properties:
  patient: {type: string, pattern: "^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$"}
  stage: {enum: [pre, post]}
  image: {type: string, minLength: 1}
  mask: {type: string}
  surface_true: {type: string}
  split: {enum: [train, val, test]}
  center: {type: string, pattern: "^\\s*-?[0-9.eE+-]+\\s*,\\s*-?[0-9.eE+-]+\\s*,\\s*-?[0-9.eE+-]+\\s*$"}
  outlet: {type: string, pattern: "^\\s*-?[0-9.eE+-]+\\s*,\\s*-?[0-9.eE+-]+\\s*,\\s*-?[0-9.eE+-]+\\s*$"}
  inlets: {type: string, pattern: "^(\\s*-?[0-9.eE+-]+\\s*,\\s*-?[0-9.eE+-]+\\s*,\\s*-?[0-9.eE+-]+\\s*)(;\\s*-?[0-9.eE+-]+\\s*,\\s*-?[0-9.eE+-]+\\s*,\\s*-?[0-9.eE+-]+\\s*)*$"}
