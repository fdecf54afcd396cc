"""Reference loops for `cargo bench --bench calibrators` (issue 19, item 4).

The bench writes its score stream and calls this script, so that cuqds and the
reference code are timed one after the other, on the same scores, in the same run:

    python calibrators_reference.py SCORES.f64 OUT_DIR ECI_REPO ONLINE_CONFORMAL_REPO

* ECI: `ECI(scores, alpha=0.1, lr=0.05, T_burnin=100, ahead=1)` from
  creator-xi/Error-quantified-Conformal-Inference `core/methods.py`, imported
  unmodified (its unused imports pandas/statsmodels are stubbed; tqdm is disabled).
* NExCP: salesforce/online_conformal's `NExConformal` loop, i.e. at each step the
  weighted quantile `utils.quantile(past, 1 - alpha, weights=gamma^age)` of every past
  score with gamma = 0.975, as `NExConformal.quantile` computes it (`utils.py` imported
  unmodified; `NExConformal` itself needs merlion and is not imported). Its cost grows
  with the stream (O(t log t) per step), so it runs on the first `NEX_STEPS` scores.

Each method prints one line `name steps seconds` and writes its thresholds to
OUT_DIR/<name>.f64 (little-endian f64) so that the bench can compare them with ours.
"""
import importlib.util
import os
import sys
import time
import types

os.environ.setdefault("TQDM_DISABLE", "1")
import numpy as np  # noqa: E402

NEX_STEPS = int(os.environ.get("CUQDS_BENCH_NEX_STEPS", "5000"))


def stub(name, **attrs):
    m = types.ModuleType(name)
    m.__dict__.update(attrs)
    sys.modules[name] = m
    return m


def load(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main():
    scores_path, out_dir, eci_repo, oc_repo = sys.argv[1:5]
    scores = np.fromfile(scores_path, dtype="<f8")
    stub("pandas", Series=object, DataFrame=object)
    stub("statsmodels")
    stub("statsmodels.tsa")
    stub("statsmodels.tsa.api", ExponentialSmoothing=None)
    stub("statsmodels.tsa.forecasting")
    stub("statsmodels.tsa.forecasting.theta", ThetaModel=None)

    methods = load(os.path.join(eci_repo, "core", "methods.py"), "eci_methods")
    t0 = time.perf_counter()
    q = methods.ECI(scores, 0.1, 0.05, 100, 1)["q"]
    dt = time.perf_counter() - t0
    print(f"eci {len(scores)} {dt:.6f}")
    np.asarray(q, dtype="<f8").tofile(os.path.join(out_dir, "eci.f64"))

    utils = load(os.path.join(oc_repo, "online_conformal", "utils.py"), "oc_utils")
    gamma = 0.9 + 3 * (1 - 0.9) / 4
    n = min(NEX_STEPS, len(scores))
    out = np.zeros(n)
    t0 = time.perf_counter()
    for t in range(n):
        arr = scores[:t]
        weights = np.exp(np.log(gamma) * np.arange(len(arr) - 1, -1, -1))
        out[t] = utils.quantile(arr, 0.9, weights=weights)
    dt = time.perf_counter() - t0
    print(f"nexcp {n} {dt:.6f}")
    out.astype("<f8").tofile(os.path.join(out_dir, "nexcp.f64"))


if __name__ == "__main__":
    main()
