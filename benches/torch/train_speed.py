"""PyTorch CPU peer of `cargo run --release -p safeauto-embed --example train_speed`: one epoch of
the BDD-X-shaped SafeAuto FusionModel (video 1024, control 28, predicates 20, H 128) on 16,384
synthetic rows at batch 2048 (8 steps), the released loss (KL of row softmaxes, tau 0.5 on the text
side) and Adam. Prints one JSON line. Same thread count as the Rust side (torch.set_num_threads).

    python3 -m venv /work/venvs/torch && /work/venvs/torch/bin/pip install torch numpy
    /work/venvs/torch/bin/python benches/torch/train_speed.py --threads 2
"""
import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def mlp(dims, dropout=0.2):
    layers = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers += [nn.Linear(a, b), nn.ReLU()]
        if i < len(dims) - 2:
            layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


class FusionModel(nn.Module):
    def __init__(self, video=1024, control=28, preds=20, h=128):
        super().__init__()
        self.video = mlp([video, 1024, 512, 256, h])
        self.control = mlp([control, 64, 128, 256, h])
        self.preds = mlp([preds, 64, 128, 256, h])
        self.fusion = mlp([h, 256, 256, 256, h])
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def forward(self, v, c, p):
        n = lambda z: z / (z.norm(dim=1, keepdim=True) + 1e-16)
        fused = 0.4 * n(self.video(v)) + 0.4 * n(self.control(c)) + 0.2 * n(self.preds(p))
        return n(self.fusion(fused))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=16384)
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--text-dim", type=int, default=384)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=2, help="the last one is timed")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    v = F.normalize(torch.randn(a.rows, 1024), dim=1)
    c = torch.randn(a.rows, 28)
    p = (torch.rand(a.rows, 20) < 0.1).float()
    t = F.normalize(torch.randn(a.rows, a.text_dim), dim=1)
    model = FusionModel()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    for epoch in range(a.epochs):
        t0 = time.perf_counter()
        perm = torch.randperm(a.rows)
        for s in range(a.rows // a.batch):
            idx = perm[s * a.batch:(s + 1) * a.batch]
            z = model(v[idx], c[idx], p[idx])
            tb = t[idx]
            q = F.softmax(tb @ tb.T / 0.5, dim=1)
            loss = F.kl_div(F.log_softmax(z @ z.T, dim=1), q, reduction="batchmean")
            opt.zero_grad()
            loss.backward()
            opt.step()
        secs = time.perf_counter() - t0
    steps = a.rows // a.batch
    print(json.dumps({"peer": f"torch {torch.__version__}", "threads": a.threads, "rows": a.rows,
                      "batch": a.batch, "steps": steps, "epoch_seconds": secs,
                      "examples_per_s": steps * a.batch / secs}))


if __name__ == "__main__":
    main()
