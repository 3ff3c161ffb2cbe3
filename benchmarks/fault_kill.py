"""Kill the tiny DAG with SIGKILL at several points, rerun, and compare with an uninterrupted run.

    .venv/bin/python benchmarks/fault_kill.py --kills 5 --out /tmp/kidmesh-faults [-o benchmarks/results_faults.md]

One reference run of the tiny configuration (tests/workflow/tiny.py: one synthetic patient,
pre and post, two viscosities) goes to OUT/reference. Then OUT/killed is started with the local
profile and its whole process group (Snakemake and every running job) is SIGKILLed after a
delay; the next start is killed again, `--kills` times at delays spread over the reference's
wall time, and a last start runs to the end. After each kill the script records every file
under results/ and checks, after the following start, that

* every output a finished job wrote before the kill is still the same file (same mtime and
  size: the rerun did not redo it),
* no temporary `.partial` file or folder is left anywhere under results/.

At the end it compares the killed run with the reference: the image stages (preprocess,
reconstruction, evaluation, validation) must be identical (byte for byte; JSON records without
their provenance and timings), and the pressure drops are reported side by side with their
relative difference: fTetWild runs pinned to the mesh seed (`kidmesh mesh --seed`,
cfd.tetwild_process; benchmarks/results_determinism.md), so on Linux that difference is 0.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "workflow"))

from tiny import run_snakemake, tiny_config  # noqa: E402

DETERMINISTIC = ("preprocess/transform.json", "preprocess/image.nii.gz", "surface.vtp", "metrics.json",
                 "validate.json", "reconstruct.json")


def snapshot(results: Path) -> dict[str, tuple[int, int]]:
    """relative path -> (mtime_ns, size) of every file under results/ (logs and benchmarks excluded)."""
    out = {}
    for path in results.rglob("*"):
        rel = path.relative_to(results).as_posix()
        if path.is_file() and not rel.startswith(("logs/", "benchmarks/")):
            st = path.stat()
            out[rel] = (st.st_mtime_ns, st.st_size)
    return out


def partials(results: Path) -> list[str]:
    return sorted(p.relative_to(results).as_posix() for p in results.rglob("*") if ".partial" in p.name)


def start(folder: Path) -> subprocess.Popen:
    """Start the DAG in `folder` as a user would after a kill: `--unlock` (a SIGKILLed Snakemake
    leaves its lock behind), then the local profile (which reruns incomplete jobs)."""
    bin_dir = Path(sys.executable).parent
    env = dict(os.environ, PATH=f"{bin_dir}:{os.environ.get('PATH', '')}")
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(ROOT / "Snakefile"), "--directory", str(folder),
           "--configfile", str(folder / "config.yaml"), "--profile", str(ROOT / "workflow" / "profiles" / "default"),
           "--cores", "2"]
    subprocess.run([*cmd, "--unlock"], cwd=folder, env=env, capture_output=True, check=True)
    return subprocess.Popen(cmd, cwd=folder, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


# record keys that say when and how fast, not what: left out of the comparison of JSON outputs
VOLATILE = {"provenance", "seconds", "wall_time_s", "timings_s", "timing_s", "created_utc"}


def _without_volatile(value):
    if isinstance(value, dict):
        return {k: _without_volatile(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [_without_volatile(v) for v in value]
    return value


def sha256(path: Path) -> str:
    """SHA-256 of a file; of a JSON record without its provenance and timings."""
    if path.suffix == ".json":
        record = _without_volatile(json.loads(path.read_text()))
        return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()
    return hashlib.sha256(path.read_bytes()).hexdigest()


def pressure_drops(folder: Path) -> dict[str, float]:
    out = {}
    for summary in sorted((folder / "results").glob("*/*/flow/*/*/summary.json")):
        rel = summary.relative_to(folder / "results").parent.as_posix()
        out[rel] = json.loads(summary.read_text())["pressure_drop_Pa"]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kills", type=int, default=5)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("-o", "--output", type=Path, default=None, help="write the markdown table here")
    args = parser.parse_args()

    ref, killed = args.out / "reference", args.out / "killed"
    for folder in (ref, killed):
        folder.mkdir(parents=True, exist_ok=False)
        tiny_config(folder)
    t0 = time.time()
    done = run_snakemake(ref, "--cores", "2")
    ref_wall = time.time() - t0
    if done.returncode != 0:
        print(done.stdout[-3000:])
        raise SystemExit("the reference run failed")
    print(f"reference run: {ref_wall:.0f} s", flush=True)

    rows, violations = [], []
    # kill points spread over the reference's wall time (each start redoes little, so later
    # points land in later rules)
    # start k is killed after k / (kills + 1) of 0.8 x the reference's wall time: a start first
    # redoes the job the previous kill interrupted, so equal delays would keep killing the same
    # long job (measured: five kills, all in the first mesh job); growing ones walk the DAG
    delays = [0.8 * ref_wall * (k + 1) / (args.kills + 1) for k in range(args.kills)]
    results = killed / "results"
    before: dict[str, tuple[int, int]] = {}
    for k, delay in enumerate(delays, 1):
        proc = start(killed)
        t_start = time.time()
        time.sleep(delay)
        if proc.poll() is not None:
            rows.append((k, round(time.time() - t_start), "none: the DAG finished before the kill",
                         len(snapshot(results)), len(partials(results)), 0))
            break
        running = subprocess.run(["ps", "-o", "args=", "--sid", str(proc.pid)], capture_output=True, text=True).stdout
        # the jobs' own processes: ".../bin/kidmesh SUBCOMMAND ..." (python + console script)
        jobs = sorted({words[i + 1] for words in map(str.split, running.splitlines())
                       for i, w in enumerate(words[:-1]) if w.endswith("/kidmesh") or w == "kidmesh"})
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        # every file present after the previous kill was written by a job whose CLI had finished
        # (outputs appear only by rename); this start must not have redone it
        after_kill = snapshot(results) if results.exists() else {}
        changed = [p for p, s in before.items() if after_kill.get(p) != s]
        violations += [f"kill {k}: {p} was rewritten" for p in changed]
        rows.append((k, round(time.time() - t_start), ", ".join(jobs) or "snakemake only",
                     len(after_kill), len(partials(results)) if results.exists() else 0, len(changed)))
        before = after_kill
        print(f"kill {k} after {delay:.0f} s: running {jobs}; {len(after_kill)} files", flush=True)
    final = start(killed)
    rc = final.wait()
    end = snapshot(results)
    violations += [f"final run: {p} was rewritten" for p, s in before.items() if end.get(p) != s]
    leftovers = partials(results)
    violations += [f"leftover {p}" for p in leftovers]
    identical, different = 0, []
    for summary in sorted((ref / "results").glob("*/*")):
        for rel in DETERMINISTIC:
            a, b = summary / rel, results / summary.relative_to(ref / "results") / rel
            if a.is_file():
                if b.is_file() and sha256(a) == sha256(b):
                    identical += 1
                else:
                    different.append(str(b.relative_to(killed)))
    dp_ref, dp_killed = pressure_drops(ref), pressure_drops(killed)
    lines = [f"Reference run {ref_wall:.0f} s; {len(rows)} kills; final start exit code {rc}.", "",
             "| kill | seconds into the start | jobs running when killed | files under results/ | .partial left at that moment | finished outputs rewritten |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]} | {r[5]} |" for r in rows]
    lines += ["", f"Deterministic outputs byte-identical to the reference: {identical} of {identical + len(different)}"
              + (f" (different: {', '.join(different)})" if different else ""), "",
              "| flow case | reference pressure drop (Pa) | after the kills (Pa) | relative difference |", "|---|---|---|---|"]
    for case, value in dp_ref.items():
        other = dp_killed.get(case)
        diff = "missing" if other is None else f"{(other - value) / value:+.2%}"
        lines.append(f"| {case} | {value:.3f} | {other if other is None else f'{other:.3f}'} | {diff} |")
    lines += ["", f"Leftover temporary files after the final run: {len(leftovers)}; violations: {len(violations)}"]
    lines += [f"- {v}" for v in violations]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.output:
        args.output.write_text(text)
    return 0 if rc == 0 and not violations and not different else 1


if __name__ == "__main__":
    raise SystemExit(main())
