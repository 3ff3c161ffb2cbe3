# KidMesh workflow: MRU -> surface -> tagged tet mesh -> flow -> pre/post report, per patient.
# Rules are thin: every step is one `kidmesh` subcommand. Configuration: config.yaml.
# The target rule stays here: Snakemake resets the default target after each include.

configfile: "config.yaml"


include: "workflow/rules/common.smk"
include: "workflow/rules/image.smk"
include: "workflow/rules/cfd.smk"
include: "workflow/rules/report.smk"


rule all:
    default_target: True
    input:
        all_targets(),
