import subprocess
import time


def test_sbatch_runs_a_job(slurm_cluster, tmp_path):
    script = tmp_path / "job.sh"
    script.write_text("#!/bin/sh\necho ran-on-$(hostname)\n")
    out = tmp_path / "job.out"
    sub = subprocess.run(["sbatch", "--parsable", "-o", str(out), str(script)], env=slurm_cluster,
                         capture_output=True, text=True, check=True)
    job_id = sub.stdout.strip().split(";")[0]
    deadline = time.time() + 60
    while time.time() < deadline and not (out.exists() and out.read_text().strip()):
        time.sleep(1)
    assert out.read_text().startswith("ran-on-")
    state = subprocess.run(["scontrol", "show", "job", job_id], env=slurm_cluster, capture_output=True,
                           text=True).stdout
    assert "JobState=COMPLETED" in state
