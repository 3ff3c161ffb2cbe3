# Surface -> flow: validation, capping + tetrahedralization, the finite-element solve.


rule pyeloplasty:
    """The virtual post-operative surface (config pyeloplasty.virtual): the pre-operative UPJ
    narrowing replaced by an Anderson-Hynes funnel, with its record (the narrowing, the target)."""
    input:
        surface=f"{stage_dir(stage=STAGES[0])}/surface.vtp",
    output:
        surface=f"{stage_dir(stage=VIRTUAL_STAGE)}/surface.vtp",
        record=f"{stage_dir(stage=VIRTUAL_STAGE)}/pyeloplasty.json",
    params:
        # radius_mm 0: the command's own target, the ureter's radius below the narrowing
        radius=f"--radius-mm {config['pyeloplasty']['radius_mm']}" if config["pyeloplasty"]["radius_mm"] > 0 else "",
        reduce=config["pyeloplasty"]["reduce_pelvis"],
        outlet=lambda wc: point_arg("--outlet", ROWS[(wc.patient, STAGES[0])]["outlet"]),
    conda:
        ENV
    log:
        f"{LOGS}/{{patient}}/{VIRTUAL_STAGE}/pyeloplasty.log",
    benchmark:
        f"{BENCH}/{{patient}}/{VIRTUAL_STAGE}/pyeloplasty.tsv"
    resources:
        mem_mb=lambda wc, attempt: 4000 * attempt,
        runtime=20,
    shell:
        "kidmesh pyeloplasty -i {input.surface} -o {output.surface} --json {output.record} {params.radius} "
        "--reduce-pelvis {params.reduce} {params.outlet} > {log} 2>&1"


rule validate:
    """Simulation-readiness of the surface; fails (with every reason in the log) if not ready."""
    input:
        surface=f"{stage_dir()}/surface.vtp",
    output:
        report=f"{stage_dir()}/validate.json",
    conda:
        ENV
    log:
        f"{LOGS}/{{patient}}/{{stage}}/validate.log",
    benchmark:
        f"{BENCH}/{{patient}}/{{stage}}/validate.tsv"
    resources:
        mem_mb=lambda wc, attempt: 2000 * attempt,
        runtime=10,
    shell:
        "kidmesh validate -i {input.surface} --json {output.report} > {log} 2>&1"


rule mesh:
    """Outlet/inlet detection, clip and cap, pytetwild, face tagging: a mesh directory. The
    virtual stage takes its landmarks from the pre-operative mesh's caps (`mesh_inputs`)."""
    input:
        unpack(mesh_inputs),
    output:
        mesh=directory(f"{stage_dir()}/mesh/edge~{{edge}}"),
    params:
        outlet=lambda wc: "" if wc.stage == VIRTUAL_STAGE else point_arg("--outlet", row(wc)["outlet"]),
        inlets=lambda wc: "" if wc.stage == VIRTUAL_STAGE else " ".join(point_arg("--inlet", p) for p in row(wc)["inlets"]),
        landmarks=lambda wc, input: f"--landmarks-from {input.landmarks}" if wc.stage == VIRTUAL_STAGE else "",
        single="--single-inlet" if config["mesh"]["single_inlet"] else "",
        extension=config["mesh"]["extension_radii"],
    conda:
        ENV
    log:
        f"{LOGS}/{{patient}}/{{stage}}/mesh_edge~{{edge}}.log",
    benchmark:
        f"{BENCH}/{{patient}}/{{stage}}/mesh_edge~{{edge}}.tsv"
    threads: 2
    resources:
        mem_mb=lambda wc, attempt: 4000 * attempt,
        runtime=30,
    shell:
        "kidmesh mesh -i {input.surface} -o {output.mesh} --edge-mm {wildcards.edge} "
        "{params.outlet} {params.inlets} {params.landmarks} {params.single} --extension-radii {params.extension} "
        "> {log} 2>&1"


rule solve:
    """Steady Stokes / Navier-Stokes on one mesh for one (viscosity, flow rate) instance."""
    input:
        mesh=f"{stage_dir()}/mesh/edge~{{edge}}",
        guess=continuation_guess,
    output:
        result=directory(flow_dir()),
    params:
        # The flow-rate sweep may need inertia (config sweeps.flow_model); the rest uses physics.model.
        model=solve_model,
        density=config["physics"]["density_kg_m3"],
        guess=lambda wc, input: f"--initial-guess {input.guess} " if input.guess else "",
    conda:
        ENV
    log:
        f"{LOGS}/{{patient}}/{{stage}}/solve_edge~{{edge}}_{PHYSICS.wildcard_pattern}.log",
    benchmark:
        f"{BENCH}/{{patient}}/{{stage}}/solve_edge~{{edge}}_{PHYSICS.wildcard_pattern}.tsv"
    threads: 2
    resources:
        mem_mb=lambda wc, attempt: 6000 * attempt,
        runtime=60,
    shell:
        "kidmesh solve -m {input.mesh} -o {output.result} --model {params.model} "
        "--viscosity {wildcards.viscosity} --density {params.density} "
        "--flow-rate {wildcards.flow} {params.guess}> {log} 2>&1"


rule uncertainty:
    """The uncertainty band of a stage (config uncertainty.samples > 0): K surfaces around the stage's,
    carried to a mesh (the base mesh moved, or meshed again at uncertainty.edge_mm) and solved with
    Stokes at the base inflow and viscosity; band.json gives the median and 5-95 % interval of every
    number."""
    input:
        surface=f"{stage_dir()}/surface.vtp",
        mesh=lambda wc: base_mesh(wc.patient, wc.stage),
        results=lambda wc: base_flow(wc.patient, wc.stage),
    output:
        band=directory(uncertainty_dir()),
    params:
        u=config["uncertainty"],
        edge=f"--edge-mm {config['uncertainty']['edge_mm']} " if config["uncertainty"]["edge_mm"] > 0
        else "--move-base-mesh ",
    conda:
        ENV
    log:
        f"{LOGS}/{{patient}}/{{stage}}/uncertainty.log",
    benchmark:
        f"{BENCH}/{{patient}}/{{stage}}/uncertainty.tsv"
    threads: 2
    resources:
        mem_mb=lambda wc, attempt: 6000 * attempt,
        runtime=120,
    shell:
        "kidmesh uncertainty -i {input.surface} --mesh-dir {input.mesh} --results {input.results} -o {output.band} "
        "--samples {params.u[samples]} --sigma-mm {params.u[sigma_mm]} {params.edge}"
        "--seed {params.u[seed]} --threads {threads} > {log} 2>&1"
