#!/usr/bin/env python3
"""Export one example PyTorch trajectory model for cuqds, both ways.

* ``<out>/<name>.pt2``: ``torch.export`` + ``torch._inductor.aoti_compile_and_package``
  (an AOTInductor package, model plugin ``torch_export``; the current route);
* ``<out>/<name>.pt``: ``torch.jit.script`` (model plugin ``torchscript``; the legacy
  route, deprecated by PyTorch).

Both come from the one definition below (``Example``) and the same seeded weights, and
both take a dynamic batch dimension B. The contract (docs/models.md, SPEC §1):

    forward(history [B, L, 2] float32)                                  (default)
    forward(history, neighbours [B, M, L, 2] float32, mask [B, M] bool) (--neighbours)
      -> (modes [B, K, J, 2] float32, logits [B, K] float32)

The package is compiled for one device (``--device``): a package compiled for cuda
runs only with ``device: cuda``. The package's metadata records what the plugin
checks before running it: ``cuqds.torch_version``, ``cuqds.device``,
``cuqds.obs_len``, ``cuqds.pred_len``, ``cuqds.modes``, ``cuqds.neighbours``.

``--eval IN OUT``: also run the eager model on ``IN`` (raw little-endian float32
histories, ``[B, L, 2]``) and write ``OUT.modes`` and ``OUT.logits`` (raw float32),
so that tests can compare the plugins' predictions with eager PyTorch.

Usage: .venv/bin/python scripts/export_model.py --out models/ [--obs-len 8]
       [--pred-len 12] [--modes 6] [--device cpu|cuda] [--neighbours] [--seed 0]
AOTInductor compiles C++ at export time: a C++ compiler (g++) must be on PATH.
"""
import argparse
import os
import sys

import torch


class Example(torch.nn.Module):
    """An MLP over the history relative to its last point (plus, with neighbours, the
    masked mean of the neighbours' positions relative to the agent's last point)."""

    def __init__(self, obs_len: int, pred_len: int, modes: int, neighbours: bool):
        super().__init__()
        self.k = modes
        self.j = pred_len
        self.neighbours = neighbours
        extra = 2 if neighbours else 0
        self.enc = torch.nn.Linear(obs_len * 2 + extra, 32)
        self.modes = torch.nn.Linear(32, modes * pred_len * 2)
        self.logits = torch.nn.Linear(32, modes)

    def head(self, history: torch.Tensor, feat: torch.Tensor):
        b = history.shape[0]
        last = history[:, -1:, :]
        h = torch.relu(self.enc(feat))
        modes = self.modes(h).reshape(b, self.k, self.j, 2) + last.unsqueeze(1)
        return modes, self.logits(h)

    def forward(self, history: torch.Tensor):
        b = history.shape[0]
        last = history[:, -1:, :]
        return self.head(history, (history - last).reshape(b, -1))


class ExampleWithNeighbours(Example):
    def forward(self, history: torch.Tensor, neighbours: torch.Tensor, mask: torch.Tensor):
        b = history.shape[0]
        last = history[:, -1:, :]
        # Mean over real neighbours of their last position relative to the agent's; a
        # sample without neighbours (or M = 0) gets zeros.
        rel = neighbours[:, :, -1, :] - last  # [B, M, 2]
        w = mask.to(history.dtype).unsqueeze(-1)  # [B, M, 1]
        pooled = (rel * w).sum(1) / w.sum(1).clamp(min=1.0)
        feat = torch.cat([(history - last).reshape(b, -1), pooled], dim=1)
        return self.head(history, feat)


def build(args) -> torch.nn.Module:
    torch.manual_seed(args.seed)
    cls = ExampleWithNeighbours if args.neighbours else Example
    return cls(args.obs_len, args.pred_len, args.modes, args.neighbours).eval()


def example_inputs(args, device):
    b, l, m = 4, args.obs_len, 3
    g = torch.Generator().manual_seed(1)
    hist = torch.randn(b, l, 2, generator=g).to(device)
    if not args.neighbours:
        return (hist,)
    nb = torch.randn(b, m, l, 2, generator=g).to(device)
    mask = torch.tensor([[True, False, True]] * b).to(device)
    return (hist, nb, mask)


def export_aoti(model, args, path):
    device = torch.device(args.device)
    model = model.to(device)
    inputs = example_inputs(args, device)
    # B is dynamic (the plugin chunks to its batch_size); with neighbours M is dynamic
    # as well (data sets differ in their maximum M, and data without neighbours have
    # M = 0).
    batch = torch.export.Dim("batch", min=1, max=1 << 20)
    if args.neighbours:
        m = torch.export.Dim("m", min=0, max=4096)
        shapes = ({0: batch}, {0: batch, 1: m}, {0: batch, 1: m})
    else:
        shapes = ({0: batch},)
    with torch.no_grad():
        ep = torch.export.export(model, inputs, dynamic_shapes=shapes)
    metadata = {
        "cuqds.torch_version": torch.__version__.split("+")[0],
        "cuqds.device": device.type,
        "cuqds.obs_len": str(args.obs_len),
        "cuqds.pred_len": str(args.pred_len),
        "cuqds.modes": str(args.modes),
        "cuqds.neighbours": "true" if args.neighbours else "false",
    }
    torch._inductor.aoti_compile_and_package(
        ep,
        package_path=path,
        # The plugin runs packages with AOTI_RUNTIME_CHECK_INPUTS=1 (shape and dtype
        # checks); without check_lowerbound=False those also require every dynamic
        # size to be >= 2, which rejects M = 0. precompile_headers=False: building the
        # precompiled header costs more than it saves for a single package (one export
        # 44-58 s with it, 37-47 s without on a 2-core machine); the package is the same.
        inductor_configs={
            "aot_inductor.metadata": metadata,
            "aot_inductor.check_lowerbound": False,
            "aot_inductor.precompile_headers": False,
        },
    )
    return model.cpu()


def export_script(model, path):
    torch.jit.script(model.cpu()).save(path)


def evaluate(model, args, src, dst):
    raw = open(src, "rb").read()
    hist = torch.frombuffer(bytearray(raw), dtype=torch.float32).reshape(-1, args.obs_len, 2)
    with torch.no_grad():
        if args.neighbours:
            b = hist.shape[0]
            modes, logits = model(hist, torch.zeros(b, 0, args.obs_len, 2), torch.zeros(b, 0, dtype=torch.bool))
        else:
            modes, logits = model(hist)
    for suffix, t in (("modes", modes), ("logits", logits)):
        with open(f"{dst}.{suffix}", "wb") as f:
            # No numpy in the virtualenv: the bytes of the float32 tensor, as a list.
            f.write(bytes(t.to(torch.float32).contiguous().view(-1).view(torch.uint8).tolist()))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--name", default="example", help="file stem (default: example)")
    p.add_argument("--obs-len", type=int, default=8)
    p.add_argument("--pred-len", type=int, default=12)
    p.add_argument("--modes", type=int, default=6)
    p.add_argument("--neighbours", action="store_true")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", choices=["pt2", "pt"], help="export only one of the two")
    p.add_argument("--eval", nargs=2, metavar=("IN", "OUT"), help="write eager outputs on IN")
    args = p.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("export_model.py: --device cuda but torch.cuda.is_available() is false")
    os.makedirs(args.out, exist_ok=True)
    model = build(args)
    stem = os.path.join(args.out, args.name)
    if args.only in (None, "pt2"):
        model = export_aoti(model, args, stem + ".pt2")
        print(f"wrote {stem}.pt2 (torch.export + AOTInductor, {args.device})")
    if args.only in (None, "pt"):
        export_script(model, stem + ".pt")
        print(f"wrote {stem}.pt (torch.jit.script)")
    if args.eval:
        evaluate(model, args, *args.eval)


if __name__ == "__main__":
    main()
