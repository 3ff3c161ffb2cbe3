# The per-patient report (the cohort summary is written by the onsuccess/onerror handlers).


rule report:
    """The patient's self-contained HTML report: pre vs post, sweeps, provenance."""
    input:
        unpack(report_inputs),
    output:
        report(f"{RESULTS}/{{patient}}/report.html", caption="../report/patient_report.rst",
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


onsuccess:
    write_cohort_summary()


onerror:
    write_cohort_summary()
