# Targets: per-stage results, sweeps, the per-patient report and the cohort summary.


def stage_targets(patient, stage):
    targets = [f"{stage_dir(patient, stage)}/validate.json",
               flow_dir(patient, stage, BASE_EDGE, physics_instance(BASE_MU, BASE_Q))]
    targets += [flow_dir(patient, stage, BASE_EDGE, inst) for inst in PHYSICS.instance_patterns]
    targets += [flow_dir(patient, stage, h, physics_instance(BASE_MU, BASE_Q)) for h in MESH_EDGES]
    if has_truth(patient, stage):
        targets.append(f"{stage_dir(patient, stage)}/metrics.json")
    return targets


def all_targets():
    return [t for p in PATIENTS for s in STAGES_OF[p] for t in stage_targets(p, s)]
