# SLURM cluster: `snakemake --profile workflow/profiles/slurm` from a login node, with the
# project's .venv on PATH (jobs inherit the environment). Needs snakemake-executor-plugin-slurm.
executor: slurm
jobs: 50
latency-wait: 60
keep-going: true
rerun-incomplete: true
printshellcmds: true
retries: 2                 # each retry asks for more memory (mem_mb grows with the attempt)
# Clusters without job accounting (no sacct) must poll with squeue:
slurm-status-command: squeue
default-resources:
  mem_mb: 4000
  runtime: 30              # minutes
  # slurm_partition: "normal"
  # slurm_account: "mylab"
set-resources:
  mesh:
    cpus_per_task: 2
  solve:
    cpus_per_task: 2
  # On a cluster with GPUs, give the network one:
  # reconstruct:
  #   slurm_partition: "gpu"
  #   gres: "gpu:1"
