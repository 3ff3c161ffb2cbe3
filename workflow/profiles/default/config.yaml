# Local runs (laptop / workstation): `snakemake --profile workflow/profiles/default`.
cores: 2
keep-going: true
rerun-incomplete: true
printshellcmds: true
retries: 1
latency-wait: 5
show-failed-logs: true
