"""Ideas beyond the paper for retrieval on bddx-real dev, explored in PyTorch.

The candle crate implements the ideas that helped (label-shaped targets, kinematic features,
sharper temperatures: the `contrastive` variant) and the yardsticks (`safeauto_embed::ceiling`).
This script measures the ideas that did not earn a port, with the same model shapes, TF-IDF
targets (scikit-learn defaults, as `TfIdf`) and metrics (act@1, gain@1; database = train.jsonl,
queries = dev.jsonl):

  paper         the paper's projector, batch 2048, 100 epochs (reference for this script)
  contrastive   kinematic control, batch 512, target 0.2 text + 0.8 same label set, tau 0.1,
                fused tau 0.1, 300 epochs (the candle `contrastive` variant)
  ce-head       a cosine softmax head over label sets on the fused embedding (cross-entropy,
                temperature 0.1) instead of the KL loss; the embedding is then searched as usual
  posterior     as ce-head, but searched by sqrt(softmax) of the head (Bhattacharyya similarity)
  pretrain-pred contrastive after pre-training the predicate tower (+ a throwaway head) on the
                16,390 rows of train_predicates.csv (10 epochs, cross-entropy over action sets)
  no-dropout    ce-head without dropout, 150 epochs: database rows memorised at their true labels
  ensemble5     contrastive, cosine similarities averaged over 5 seeds
  classifier    (yardstick) an MLP classifier of label sets on the same inputs: argmax accuracy

    /work/venvs/torch/bin/python benches/torch/bddx_ideas.py [--data ../shared/data/bddx-real]
        [--seeds 3] [--only a,b] [--json]
"""

import argparse
import collections
import csv
import json
import re
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

SCHEMA_PREDICATES = json.load(open(__file__.rsplit("/benches/", 1)[0] + "/schemas/bddx.json"))["predicates"]


def load(path):
    X, P, L, T = [], [], [], []
    for line in open(path):
        if not line.strip():
            continue
        r = json.loads(line)
        c = r["control"]
        X.append(c["speed"] + c["curvature"] + c["acceleration"] + c["course"])
        on = set(r["env_predicates"] + r["cs_predicates"])
        P.append([float(p in on) for p in SCHEMA_PREDICATES])
        L.append(tuple(sorted(r["action_predicates"])))
        T.append(r["action"] + " " + r["justification"].lower())
    return np.array(X, np.float32), np.array(P, np.float32), L, T


def tokens(t):
    return re.findall(r"\w\w+", t.lower())


def tfidf(fit_texts, *encode):
    df = collections.Counter()
    for t in fit_texts:
        df.update(set(tokens(t)))
    vocab = {w: i for i, w in enumerate(df)}
    n = len(fit_texts)
    idf = np.array([np.log((1 + n) / (1 + df[w])) + 1 for w in vocab])
    out = []
    for texts in encode:
        m = np.zeros((len(texts), len(vocab)))
        for i, t in enumerate(texts):
            for w in tokens(t):
                if w in vocab:
                    m[i, vocab[w]] += idf[vocab[w]]
        out.append(m / np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12))
    return out


def kinematic(X):
    ch = X.reshape(-1, 4, 7)
    return np.concatenate([X, ch[:, :, -1], ch[:, :, -1] - ch[:, :, 0], ch.mean(2), ch.std(2)], 1)


def tower(i, dims, h, dropout):
    layers, d = [], i
    for o in dims + [h]:
        layers += [nn.Linear(d, o), nn.ReLU(), nn.Dropout(dropout)]
        d = o
    return nn.Sequential(*layers)


class Fusion(nn.Module):
    """The paper's model without video: towers with ReLU on the last layer, L2, 2/3 + 1/3 fusion."""

    def __init__(self, cdim, pdim, classes, h=128, dropout=0.2):
        super().__init__()
        self.c = tower(cdim, [64, 128, 256], h, dropout)
        self.p = tower(pdim, [64, 128, 256], h, dropout)
        self.f = tower(h, [256, 256, 256], h, dropout)
        self.head = nn.Linear(h, classes)

    def forward(self, c, p):
        zc, zp = F.normalize(self.c(c), dim=1), F.normalize(self.p(p), dim=1)
        return F.normalize(self.f(0.4 / 0.6 * zc + 0.2 / 0.6 * zp), dim=1)


class Data:
    def __init__(self, root):
        Xtr, Ptr, self.Ltr, Ttr = load(root + "/train.jsonl")
        Xd, Pd, self.Ld, Td = load(root + "/dev.jsonl")
        self.A, self.B = tfidf(Ttr, Ttr, Td)
        self.S = self.B @ self.A.T
        self.random = self.S.mean()
        self.oracle = self.S.max(1).mean()
        self.classes = sorted(set(self.Ltr))
        ids = {k: i for i, k in enumerate(self.classes)}
        self.ytr = torch.tensor([ids[l] for l in self.Ltr])
        self.yd = np.array([ids.get(l, -1) for l in self.Ld])
        self.raw = (torch.tensor(Xtr), torch.tensor(Xd))
        K, Kd = kinematic(Xtr), kinematic(Xd)
        mu, sd = K.mean(0), K.std(0) + 1e-6
        self.kin = (torch.tensor((K - mu) / sd), torch.tensor((Kd - mu) / sd))
        mu, sd = Xtr.mean(0), Xtr.std(0) + 1e-6
        self.hist = (torch.tensor((Xtr - mu) / sd), torch.tensor((Xd - mu) / sd))
        self.P = (torch.tensor(Ptr), torch.tensor(Pd))
        self.At = torch.tensor(self.A, dtype=torch.float32)
        self.Lstr = np.array([str(l) for l in self.Ltr]), np.array([str(l) for l in self.Ld])
        rows = list(csv.reader(open(root + "/train_predicates.csv")))
        hdr, R = rows[0], np.array(rows[1:], np.float32)
        acts = hdr[:16]
        self.pre_P = torch.tensor(R[:, [hdr.index(p) for p in SCHEMA_PREDICATES]])
        pre_L = [tuple(sorted(a for a, v in zip(acts, r[:16]) if v > 0)) for r in R]
        all_sets = {k: i for i, k in enumerate(sorted(set(pre_L)))}
        self.pre_y = torch.tensor([all_sets[l] for l in pre_L])
        self.pre_classes = len(all_sets)

    def score(self, sim):
        nn1 = sim.argmax(1)
        act = (self.Lstr[0][nn1] == self.Lstr[1]).mean()
        gain = (self.S[np.arange(len(nn1)), nn1].mean() - self.random) / (self.oracle - self.random)
        return float(act), float(gain)


def train(d, seed, feats="hist", label_weight=0.0, tau=0.5, fused_tau=1.0, batch=2048, epochs=100,
          ce=False, dropout=0.2, pretrain=0, search="embedding"):
    torch.manual_seed(seed)
    C, Cd = getattr(d, feats)
    P, Pd = d.P
    m = Fusion(C.shape[1], P.shape[1], len(d.classes), dropout=dropout)
    if pretrain:
        head = nn.Linear(128, d.pre_classes)
        opt = torch.optim.Adam(list(m.p.parameters()) + list(head.parameters()), 1e-3)
        for _ in range(pretrain):
            perm = torch.randperm(len(d.pre_P))
            for i in range(0, len(perm) - 255, 256):
                b = perm[i:i + 256]
                z = F.normalize(m.p(d.pre_P[b]), dim=1)
                loss = F.cross_entropy(z @ F.normalize(head.weight, dim=1).T / 0.1, d.pre_y[b])
                opt.zero_grad()
                loss.backward()
                opt.step()
    opt = torch.optim.Adam(m.parameters(), 1e-3)
    n = len(C)
    b_size = min(batch, n)
    for _ in range(epochs):
        m.train()
        perm = torch.randperm(n) if b_size < n else torch.arange(n)
        for i in range(0, n - b_size + 1, b_size):
            b = perm[i:i + b_size]
            z = m(C[b], P[b])
            if ce:
                w = F.normalize(m.head.weight, dim=1)
                loss = F.cross_entropy(z @ w.T / 0.1, d.ytr[b])
            else:
                st = d.At[b] @ d.At[b].T
                if label_weight > 0:
                    same = (d.ytr[b][:, None] == d.ytr[b][None, :]).float()
                    st = (1 - label_weight) * st + label_weight * same
                loss = F.kl_div(F.log_softmax(z @ z.T / fused_tau, 1), F.softmax(st / tau, 1),
                                reduction="batchmean")
            opt.zero_grad()
            loss.backward()
            opt.step()
    m.eval()
    with torch.no_grad():
        za, zb = m(C, P), m(Cd, Pd)
        if search == "posterior":
            w = F.normalize(m.head.weight, dim=1)
            za, zb = (F.softmax(x @ w.T / 0.1, 1).sqrt() for x in (za, zb))
        return (zb @ za.T).numpy()


def classifier(d, seed, epochs=50):
    torch.manual_seed(seed)
    C, Cd = d.kin
    P, Pd = d.P
    x, xd = torch.cat([C, P], 1), torch.cat([Cd, Pd], 1)
    m = nn.Sequential(nn.Linear(x.shape[1], 256), nn.ReLU(), nn.Dropout(0.2), nn.Linear(256, 256),
                      nn.ReLU(), nn.Dropout(0.2), nn.Linear(256, len(d.classes)))
    opt = torch.optim.Adam(m.parameters(), 1e-3, weight_decay=1e-4)
    for _ in range(epochs):
        m.train()
        perm = torch.randperm(len(x))
        for i in range(0, len(x), 128):
            b = perm[i:i + 128]
            loss = F.cross_entropy(m(x[b]), d.ytr[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
    m.eval()
    with torch.no_grad():
        return float((m(xd).argmax(1).numpy() == d.yd).mean())


CONTRASTIVE = dict(feats="kin", label_weight=0.8, tau=0.1, fused_tau=0.1, batch=512, epochs=300)
IDEAS = {
    "paper": dict(),
    "contrastive": CONTRASTIVE,
    "ce-head": dict(feats="kin", ce=True, batch=128, epochs=100),
    "posterior": dict(feats="kin", ce=True, batch=128, epochs=100, search="posterior"),
    "pretrain-pred": dict(CONTRASTIVE, pretrain=10),
    "no-dropout": dict(feats="kin", ce=True, batch=128, epochs=150, dropout=0.0),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=__file__.rsplit("/benches/", 1)[0] + "/../shared/data/bddx-real")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--only", default="")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    d = Data(a.data)
    only = set(filter(None, a.only.split(",")))
    rows = []
    for name, kw in list(IDEAS.items()) + [("ensemble5", None), ("classifier", None)]:
        if only and name not in only:
            continue
        t0 = time.time()
        if name == "ensemble5":
            sims = [train(d, s, **CONTRASTIVE) for s in range(5)]
            runs = [d.score(np.mean(sims, 0))]
        elif name == "classifier":
            runs = [(classifier(d, s), float("nan")) for s in range(a.seeds)]
        else:
            runs = [d.score(train(d, s, **kw)) for s in range(a.seeds)]
        acts, gains = zip(*runs)
        rows.append(dict(idea=name, act_at_1=float(np.mean(acts)), act_at_1_sd=float(np.std(acts)),
                         gain_at_1=float(np.mean(gains)), runs=len(runs), seconds=time.time() - t0))
        if not a.json:
            r = rows[-1]
            print(f"{name:<14} act@1 {r['act_at_1']:.3f} ±{r['act_at_1_sd']:.3f}  gain@1 "
                  f"{r['gain_at_1']:.3f}  ({r['runs']} runs, {r['seconds']:.0f} s)", flush=True)
    if a.json:
        json.dump(dict(random=float(d.random), oracle=float(d.oracle), ideas=rows), sys.stdout, indent=1)
        print()


if __name__ == "__main__":
    main()
