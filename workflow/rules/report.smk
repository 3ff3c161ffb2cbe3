# The per-patient report and the cohort summary.


rule report:
    """The patient's self-contained HTML report: pre vs post (or one stage alone), sweeps, provenance."""
    input:
        unpack(report_inputs),
    output:
        report(report_path("{patient}"), caption="../report/patient_report.rst",
               category="Patients", labels={"patient": "{patient}"}),
    params:
        args=report_args,
    log:
        f"{LOGS}/{{patient}}/report.log",
    benchmark:
        f"{BENCH}/{{patient}}/report.tsv"
    conda:
        ENV
    resources:
        mem_mb=lambda wc, attempt: 3000 * attempt,
        runtime=20,
    shell:
        "kidmesh report --patient {wildcards.patient} {params.args} -o {output} > {log} 2>&1"


rule cohort_summary:
    """One row per patient: pressure drop, resistance, WSS and their changes, or the failed rule
    and its message (read from the rules' logs by foundation.run_status)."""
    input:
        patient_targets(),
        sheet=DEMO_SHEET if DEMO else config["patients"],
    output:
        tsv=COHORT_SUMMARY["tsv"],
        html=report(COHORT_SUMMARY["html"], caption="../report/cohort_summary.rst", category="Cohort"),
        failures=FAILURES,
    log:
        f"{LOGS}/cohort_summary.log",
    benchmark:
        f"{BENCH}/cohort_summary.tsv"
    localrule: True
    run:
        if write_cohort_summary(output.tsv, output.html, output.failures, log[0]) != 0:
            raise WorkflowError(f"the cohort summary failed: see {log[0]}")


onerror:
    # Snakemake runs no job after a failed job it depends on, so after a failure the rule above
    # cannot run: the same summary, from what exists, lists the failed patients with their reasons.
    if write_cohort_summary(COHORT_SUMMARY["tsv"], COHORT_SUMMARY["html"], FAILURES,
                            f"{LOGS}/cohort_summary.log", stale=True) != 0:
        logger.error(f"the cohort summary failed: see {LOGS}/cohort_summary.log")
    else:
        logger.info(f"cohort summary, with the failed patients and why: {COHORT_SUMMARY['html']}")
