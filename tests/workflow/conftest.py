"""A one-node SLURM cluster on this machine for the profile test (needs root, slurm-wlm, munge)."""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

_DAEMONS = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo")


def _slurm_conf(folder: Path, host: str) -> str:
    cpus = os.cpu_count() or 1
    mem_mb = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20 * 0.8)
    return "\n".join([
        "ClusterName=kidmeshtest", f"SlurmctldHost={host}", "SlurmUser=root", "SlurmdUser=root",
        "AuthType=auth/munge", f"StateSaveLocation={folder}/state", f"SlurmdSpoolDir={folder}/spool",
        f"SlurmctldPidFile={folder}/slurmctld.pid", f"SlurmdPidFile={folder}/slurmd.pid",
        "SlurmctldPort=16817", "SlurmdPort=16818",
        "ProctrackType=proctrack/linuxproc", "TaskPlugin=task/none",
        "AccountingStorageType=accounting_storage/none", "JobAcctGatherType=jobacct_gather/none",
        "SchedulerType=sched/backfill", "SelectType=select/cons_tres",
        "SelectTypeParameters=CR_Core_Memory", "MinJobAge=600", "ReturnToService=2",
        f"SlurmctldLogFile={folder}/slurmctld.log", f"SlurmdLogFile={folder}/slurmd.log",
        f"NodeName={host} CPUs={cpus} RealMemory={mem_mb} State=UNKNOWN",
        f"PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP", ""])


def _munge_running() -> bool:
    return subprocess.run(["sh", "-c", "munge -n | unmunge"], capture_output=True).returncode == 0


@pytest.fixture(scope="session")
def slurm_cluster(tmp_path_factory):
    """Start munged (if needed), slurmctld and slurmd; yield the environment for clients."""
    missing = [d for d in _DAEMONS if shutil.which(d) is None]
    if missing:
        pytest.skip(f"SLURM test needs Debian's slurm-wlm and munge (missing: {', '.join(missing)}); "
                    "`make test` installs them when run as root")
    if os.geteuid() != 0:
        pytest.skip("the one-node SLURM cluster is started as root")
    folder = tmp_path_factory.mktemp("slurm")
    (folder / "state").mkdir()
    (folder / "spool").mkdir()
    host = socket.gethostname().split(".")[0]
    # srun inside a job finds its configuration only at the default path (the executor plugin
    # clears SLURM_* variables), so the test cluster's slurm.conf goes there for the session.
    conf = Path("/etc/slurm/slurm.conf")
    if conf.exists() and "ClusterName=kidmeshtest" not in conf.read_text():
        pytest.skip(f"{conf} belongs to a real SLURM installation; not starting a test cluster over it")
    conf.parent.mkdir(parents=True, exist_ok=True)
    conf.write_text(_slurm_conf(folder, host))
    env = dict(os.environ, SLURM_CONF=str(conf))
    if not _munge_running():
        Path("/run/munge").mkdir(parents=True, exist_ok=True)
        shutil.chown("/run/munge", "munge", "munge")
        subprocess.run(["munged", "--force"], check=True, capture_output=True)
    procs = []
    try:
        for daemon in ("slurmctld", "slurmd"):
            # -D keeps each daemon in the foreground as our child, so the test can stop it.
            procs.append(subprocess.Popen([daemon, "-D", "-f", str(conf)], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.time() + 60
        while time.time() < deadline:
            out = subprocess.run(["sinfo", "-h", "-o", "%t"], env=env, capture_output=True, text=True)
            if out.returncode == 0 and out.stdout.strip() in ("idle", "mix", "alloc"):
                break
            time.sleep(1)
        else:
            pytest.fail(f"SLURM did not come up; see {folder}/slurmctld.log and slurmd.log")
        yield env
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
        conf.unlink(missing_ok=True)
