# Image -> surface: synthetic demo cohort, preprocessing, reconstruction, evaluation.


rule phantom:
    """Synthetic demo cohort (only when config.yaml names no patients sheet)."""
    output:
        sheet=DEMO_SHEET,
        images=[ROWS[k]["image"] for k in sorted(ROWS)] if DEMO else [],
        masks=[ROWS[k]["mask"] for k in sorted(ROWS)] if DEMO else [],
        truths=[ROWS[k]["surface_true"] for k in sorted(ROWS)] if DEMO else [],
    params:
        out=lambda wc, output: str(Path(output.sheet).parent),
        n=config["demo"]["patients"],
        seed=config["demo"]["seed"],
        size=config["demo"]["size"],
        voxel=config["demo"]["voxel_mm"],
        snr=config["demo"]["snr"],
    conda:
        ENV
    log:
        f"{LOGS}/phantom.log",
    benchmark:
        f"{BENCH}/phantom.tsv"
    resources:
        mem_mb=lambda wc, attempt: 2000 * attempt,
        runtime=20,
    shell:
        "kidmesh phantom --out {params.out} --patients {params.n} --seed {params.seed} "
        "--size {params.size} --voxel-mm {params.voxel} --snr {params.snr} > {log} 2>&1"


rule preprocess:
    """RAS, isotropic resampling, kidney crop, z-score: the network input and its transform."""
    wildcard_constraints:
        stage="|".join(STAGES),   # measured stages only: the virtual one is made by rule pyeloplasty
    input:
        image=lambda wc: row(wc)["image"],
    output:
        volume=f"{stage_dir()}/preprocess/input.nii.gz",
        transform=f"{stage_dir()}/preprocess/transform.json",
    params:
        out=lambda wc, output: str(Path(output.transform).parent),
        spacing=config["preprocess"]["spacing_mm"],
        size=config["preprocess"]["size"],
        center=lambda wc: point_arg("--center", row(wc)["center"]),
        series=lambda wc: path_arg("--series", row(wc)["series"]),
        locator=lambda wc: locator_args(row(wc)) if not row(wc)["center"] else "",
    conda:
        ENV
    log:
        f"{LOGS}/{{patient}}/{{stage}}/preprocess.log",
    benchmark:
        f"{BENCH}/{{patient}}/{{stage}}/preprocess.tsv"
    resources:
        mem_mb=lambda wc, attempt: 2000 * attempt,
        runtime=10,
    shell:
        "kidmesh preprocess -i {input.image:q} {params.series} -o {params.out} --spacing {params.spacing} "
        "--size {params.size} {params.center} {params.locator} > {log} 2>&1"


rule reconstruct:
    """The collecting-system surface in world mm (KidMesh network or the classical baseline, or the
    sheet's own segmentation), and the same reconstruction as a mask on the image's grid."""
    wildcard_constraints:
        stage="|".join(STAGES),   # measured stages only: the virtual one is made by rule pyeloplasty
    input:
        unpack(reconstruct_inputs),
    output:
        surface=f"{stage_dir()}/surface.vtp",
        report=f"{stage_dir()}/reconstruct.json",
        mask=f"{stage_dir()}/reconstruction_mask.nii.gz",
    params:
        source=reconstruct_source,
    conda:
        ENV
    log:
        f"{LOGS}/{{patient}}/{{stage}}/reconstruct.log",
    benchmark:
        f"{BENCH}/{{patient}}/{{stage}}/reconstruct.tsv"
    resources:
        mem_mb=lambda wc, attempt: 4000 * attempt,
        runtime=20,
        gpu=0,
    shell:
        "kidmesh reconstruct {params.source} -o {output.surface} --json {output.report} "
        "--mask-out {output.mask} > {log} 2>&1"


rule evaluate:
    """Reconstruction metrics against the known truth (synthetic patients, or a given surface)."""
    wildcard_constraints:
        stage="|".join(STAGES),   # measured stages only: the virtual one is made by rule pyeloplasty
    input:
        surface=f"{stage_dir()}/surface.vtp",
        truth=lambda wc: row(wc)["surface_true"],
    output:
        metrics=f"{stage_dir()}/metrics.json",
        table=f"{stage_dir()}/metrics.csv",
    params:
        mask=lambda wc: path_arg("--mask", row(wc)["mask"]),
    conda:
        ENV
    log:
        f"{LOGS}/{{patient}}/{{stage}}/evaluate.log",
    benchmark:
        f"{BENCH}/{{patient}}/{{stage}}/evaluate.tsv"
    resources:
        mem_mb=lambda wc, attempt: 2000 * attempt,
        runtime=10,
    shell:
        "kidmesh evaluate --pred {input.surface} --truth {input.truth:q} {params.mask} "
        "--json {output.metrics} --csv {output.table} > {log} 2>&1"
