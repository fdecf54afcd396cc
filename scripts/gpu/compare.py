#!/usr/bin/env python3
"""The judging half of the GPU check (gpu-bundle/run.sh; docs/models.md, "The GPU check").

Each subcommand prints one line ``PASS|FAIL <check> <leg>: ...`` and appends one JSON
record to ``RECORDS`` (a JSON-lines file), which ``report`` turns into gpu-check.json.
Standard library only: it runs on the GPU image's python3 as it is.

  compare.py run RECORDS CHECK LEG RUN_DIR [--against CPU_RUN_DIR] [--device D] SPECS...
      a `cuqds run` directory: its metrics are finite, its training (if any) ran on D,
      and with --against its metrics agree with the CPU run's within SPECS
      (``metric:rtol:atol``: |cuda - cpu| <= atol + rtol * |cpu|, every cell).
  compare.py json RECORDS CHECK LEG FILE [--max KEY=LIMIT ...]
      a JSON object printed by a bundled program: every number is finite, and KEY is
      at most LIMIT.
  compare.py fail RECORDS CHECK LEG MESSAGE  /  compare.py skip RECORDS CHECK LEG MESSAGE
  (any: --fig KEY=VALUE adds a figure that run.sh measured, e.g. the wall time)
  compare.py report RECORDS OUT_JSON [KEY=VALUE ...]
      gpu-check.json: the header fields, then every record; prints the closing line
      and exits 1 if any record failed.
"""
import json
import math
import os
import sys


FIGS = {}  # --fig KEY=VALUE of the command line: figures measured by run.sh


def emit(records, check, leg, status, message, figures=None):
    rec = {"check": check, "leg": leg, "status": status, "message": message}
    rec.update(FIGS)
    rec.update(figures or {})
    with open(records, "a") as f:
        f.write(json.dumps(rec) + "\n")
    print(f"{status} {check} {leg}: {message}", flush=True)
    return 0 if status != "FAIL" else 1


def finite(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def load_run(run_dir):
    """summary.json's cells (axes, metrics) and the training reports of the run."""
    with open(os.path.join(run_dir, "summary.json")) as f:
        cells = json.load(f)
    trainings = []
    tdir = os.path.join(run_dir, "training")
    for name in sorted(os.listdir(tdir)) if os.path.isdir(tdir) else []:
        path = os.path.join(tdir, name, "train.json")
        if os.path.exists(path):
            with open(path) as f:
                trainings.append(json.load(f))
    return cells, trainings


def cmd_run(records, check, leg, run_dir, rest):
    against, device, specs = None, None, []
    it = iter(rest)
    for a in it:
        if a == "--against":
            against = next(it)
        elif a == "--device":
            device = next(it)
        else:
            specs.append(a)
    try:
        cells, trainings = load_run(run_dir)
    except (OSError, ValueError) as e:
        return emit(records, check, leg, "FAIL", f"cannot read the run in {run_dir}: {e}")
    names = [s.split(":")[0] for s in specs]
    figures = {"metrics": {c["cell"]: {m: c["metrics"].get(m) for m in names} for c in cells}}
    if trainings:
        t = trainings[0]
        figures["training"] = {k: t.get(k) for k in ("device", "samples_per_second", "seconds", "best_epoch")}
    bad = [f"cell {c['cell']} {m} = {c['metrics'].get(m)}" for c in cells for m in names
           if not finite(c["metrics"].get(m))]
    if not cells:
        bad.append("summary.json has no cells")
    # train.json names the device as the engine resolved it: "cpu", "cuda:0".
    on = lambda t: str(t.get("device")).split(":")[0]
    if device and trainings and any(on(t) != device for t in trainings):
        bad.append(f"trained on {[t.get('device') for t in trainings]}, expected {device}")
    if against and not bad:
        try:
            ref, _ = load_run(against)
        except (OSError, ValueError) as e:
            return emit(records, check, leg, "FAIL", f"cannot read the CPU run in {against}: {e}", figures)
        if [c["cell"] for c in ref] != [c["cell"] for c in cells]:
            bad.append(f"cells differ: cpu {[c['cell'] for c in ref]}, cuda {[c['cell'] for c in cells]}")
        for r, c in zip(ref, cells):
            for spec in specs:
                m, rtol, atol = spec.split(":")
                x, y = r["metrics"].get(m), c["metrics"].get(m)
                if not finite(x) or abs(x - y) > float(atol) + float(rtol) * abs(x):
                    bad.append(f"cell {c['cell']} {m}: cpu {x:.6g}, cuda {y:.6g} (rtol {rtol}, atol {atol})")
    if bad:
        return emit(records, check, leg, "FAIL", "; ".join(bad[:8]), figures)
    first = cells[0]["metrics"]
    shown = ", ".join(f"{m} {first[m]:.4g}" for m in names[:4])
    if trainings and finite(trainings[0].get("samples_per_second")) and trainings[0]["samples_per_second"] > 0:
        shown += f"; training {trainings[0]['samples_per_second']:.0f} samples/s on {trainings[0].get('device')}"
    if against:
        shown += " (every cell within tolerance of the CPU run)"
    return emit(records, check, leg, "PASS", f"cell {cells[0]['cell']}: {shown}", figures)


def cmd_json(records, check, leg, path, rest):
    limits = dict(a.split("=", 1) for a in rest if a != "--max")
    try:
        with open(path) as f:
            obj = json.loads(f.read().strip().splitlines()[-1])
    except (OSError, ValueError, IndexError) as e:
        return emit(records, check, leg, "FAIL", f"no JSON result in {path}: {e}")
    bad = [f"{k} = {v}" for k, v in obj.items() if isinstance(v, float) and not math.isfinite(v)]
    for k, lim in limits.items():
        if not finite(obj.get(k)) or obj[k] > float(lim):
            bad.append(f"{k} = {obj.get(k)} (at most {lim})")
    shown = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in obj.items())
    return emit(records, check, leg, "FAIL" if bad else "PASS", "; ".join(bad) if bad else shown, obj)


def cmd_report(records, out_json, rest):
    header = dict(a.split("=", 1) for a in rest)
    recs = []
    if os.path.exists(records):
        with open(records) as f:
            recs = [json.loads(line) for line in f if line.strip()]
    failed = [r for r in recs if r["status"] == "FAIL"]
    skipped = [r for r in recs if r["status"] == "SKIP"]
    verdict = "FAIL" if failed or not recs else "PASS"
    doc = dict(header, verdict=verdict, passed=sum(r["status"] == "PASS" for r in recs),
               failed=len(failed), skipped=len(skipped), records=recs)
    with open(out_json, "w") as f:
        json.dump(doc, f, indent=2)
        f.write("\n")
    note = f", {len(skipped)} CUDA legs skipped (no GPU)" if skipped else ""
    print(f"{doc['passed']} passed, {len(failed)} failed{note}")
    print(f"gpu-check: {verdict}")
    return 0 if verdict == "PASS" else 1


def as_number(v):
    try:
        return float(v)
    except ValueError:
        return v


def main(argv):
    while "--fig" in argv:
        i = argv.index("--fig")
        key, value = argv[i + 1].split("=", 1)
        FIGS[key] = as_number(value)
        del argv[i : i + 2]
    if len(argv) < 3:
        sys.exit(__doc__)
    cmd, records = argv[1], argv[2]
    if cmd == "report":
        return cmd_report(records, argv[3], argv[4:])
    check, leg = argv[3], argv[4]
    if cmd == "run":
        return cmd_run(records, check, leg, argv[5], argv[6:])
    if cmd == "json":
        return cmd_json(records, check, leg, argv[5], argv[6:])
    if cmd in ("fail", "skip"):
        return emit(records, check, leg, cmd.upper(), " ".join(argv[5:]))
    sys.exit(f"compare.py: unknown command {cmd}\n{__doc__}")


if __name__ == "__main__":
    sys.exit(main(sys.argv))
