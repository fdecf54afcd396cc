"""PyTorch reference for `cargo bench --bench training` (issue 3).

The same networks as plugins/models/mlp.rs and plugins/models/gru.rs (layer sizes,
normalisation, heads, the constant-velocity + anchor prior of nets::Prior with
zero-initialised output layers) and the same training step as src/train.rs: forward,
winner-takes-all smooth-L1 on the best-FDE mode + cross-entropy on the logits,
`loss.item()` (the trainer reads every batch loss), zero_grad, backward, global
gradient-norm clipping at 5, AdamW (lr 1e-3, weight decay 1e-4). Every step gathers
a shuffled minibatch from the training tensors, as the trainer builds each batch from
the data. The data are random (same shapes as the synthetic data): throughput does not
depend on the values.

Prints one line: `samples_per_second <float>`.
"""
import argparse
import time

import torch
from torch import nn
import torch.nn.functional as F


def cv_prior(hist, pred):
    # nets::cv_prior: t * the mean displacement over the last 4 observed steps.
    l = hist.shape[1]
    w = min(4, l - 1)  # nets::CV_WINDOW
    v = (hist[:, l - 1] - hist[:, l - 1 - w]) / w
    t = torch.arange(1, pred + 1, dtype=torch.float32).view(1, -1, 1)
    return v.unsqueeze(1) * t


def zero_linear(a, b):
    # nets::zero_init: the regression output layer starts at zero.
    lin = nn.Linear(a, b)
    nn.init.zeros_(lin.weight)
    nn.init.zeros_(lin.bias)
    return lin


class Mlp(nn.Module):
    def __init__(self, obs, pred, modes, hidden):
        super().__init__()
        dims = [obs * 2] + hidden
        layers = []
        for a, b in zip(dims, dims[1:]):
            # nets::mlp puts a ReLU after every layer, the last one included.
            layers += [nn.Linear(a, b), nn.ReLU()]
        self.encoder = nn.Sequential(*layers)
        self.modes = zero_linear(dims[-1], modes * pred * 2)
        self.logits = nn.Linear(dims[-1], modes)
        # nets::Prior's anchors (a buffer; their values do not affect the speed).
        self.register_buffer("anchors", torch.randn(modes, pred, 2) * 0.1)
        self.k, self.j = modes, pred

    def forward(self, hist, hs, fs):
        last = hist[:, -1:, :]
        rel = (hist - last) / hs
        b = rel.shape[0]
        enc = self.encoder(rel.reshape(b, -1))
        modes = self.modes(enc).view(b, self.k, self.j, 2)
        base = cv_prior(hist, self.j) + last
        return (modes + self.anchors) * fs + base.unsqueeze(1), self.logits(enc)


class Gru(nn.Module):
    def __init__(self, obs, pred, modes, hidden):
        super().__init__()
        self.encoder = nn.GRU(4, hidden, batch_first=True)
        self.decoder = nn.GRU(3, hidden, batch_first=True)
        self.init = nn.Linear(hidden, hidden)
        self.out = zero_linear(hidden, modes * 2)
        self.logits = nn.Linear(hidden, modes)
        self.register_buffer("anchors", torch.randn(modes, pred, 2) * 0.1)
        self.k, self.j, self.h = modes, pred, hidden

    def forward(self, hist, hs, fs):
        k, j, h = self.k, self.j, self.h
        last = hist[:, -1:, :]
        rel = (hist - last) / hs
        b, l = rel.shape[0], rel.shape[1]
        vel = (rel[:, 1:] - rel[:, :-1]) * max(l - 1, 1)  # nets::velocity_gain
        feats = torch.cat([rel, torch.cat([torch.zeros_like(rel[:, :1]), vel], 1)], 2)
        _, state = self.encoder(feats, torch.zeros(1, b, h))
        enc = state.squeeze(0)
        logits = self.logits(enc)
        s0 = torch.tanh(self.init(enc)).unsqueeze(0)
        v0 = cv_prior(rel, 1)  # [B, 1, 2]
        t = (torch.arange(1, j + 1, dtype=torch.float32) / j).view(1, j, 1).expand(b, j, 1)
        inp = torch.cat([(v0 * max(l - 1, 1)).expand(b, j, 2), t], 2)
        out, _ = self.decoder(inp, s0)
        corr = self.out(out).view(b, j, k, 2).permute(0, 2, 1, 3)
        v = v0.unsqueeze(1) + corr / j
        pos = v.cumsum(2) * hs + (self.anchors * fs).unsqueeze(0) + last.unsqueeze(1)
        return pos, logits


def multimodal_loss(modes, logits, fut):
    # contract/src/train.rs::multimodal_loss
    with torch.no_grad():
        fde = (modes[:, :, -1] - fut[:, -1].unsqueeze(1)).square().sum(-1)
        winner = fde.argmin(-1)
    idx = winner.view(-1, 1, 1, 1).expand(-1, 1, modes.shape[2], 2)
    best = modes.gather(1, idx).squeeze(1)
    reg = F.smooth_l1_loss(best, fut, reduction="none", beta=1.0).sum(2).mean()
    return reg + F.cross_entropy(logits, winner)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", choices=["mlp", "gru"], required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--train", type=int, required=True, help="training samples per epoch")
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--warmup", type=int, default=5, help="untimed steps first")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--obs", type=int, default=20)
    ap.add_argument("--pred", type=int, default=30)
    ap.add_argument("--modes", type=int, default=6)
    ap.add_argument("--hidden", type=str, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    if a.model == "mlp":
        hidden = [int(x) for x in (a.hidden or "128,128").split(",")]
        net = Mlp(a.obs, a.pred, a.modes, hidden)
    else:
        net = Gru(a.obs, a.pred, a.modes, int(a.hidden or 64))
    # Random-walk trajectories of the synthetic data's shapes and rough scale.
    steps = torch.randn(a.train, a.obs + a.pred, 2).cumsum(1)
    hist, fut = steps[:, : a.obs].contiguous(), steps[:, a.obs :].contiguous()
    last = hist[:, -1:, :]
    hs = ((hist - last).square().mean().sqrt()).view(1)
    fs = ((fut - last).square().mean().sqrt()).view(1)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)

    def step(ix):
        h, f = hist[ix], fut[ix]
        modes, logits = net(h, hs, fs)
        loss = multimodal_loss(modes, logits, f)
        _ = loss.item()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()

    for _ in range(a.warmup):
        step(torch.randint(0, a.train, (a.batch,)))
    t0 = time.perf_counter()
    seen = 0
    for _ in range(a.epochs):
        order = torch.randperm(a.train)
        for ix in order.split(a.batch):
            step(ix)
            seen += len(ix)
    dt = time.perf_counter() - t0
    print(f"samples_per_second {seen / dt:.1f}")


if __name__ == "__main__":
    main()
