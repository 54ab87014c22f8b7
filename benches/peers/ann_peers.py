#!/usr/bin/env python3
"""Peer ANN libraries on the exact vectors/queries/ground truth written by safeauto-index's
bench harness (`bench::recall` with a Python given): hnswlib and FAISS HNSW, inner product on
unit vectors, same M / ef_construction, build on all cores, search one query at a time on one
thread (ann-benchmarks' rule), best of 3 passes per ef. Prints nothing but progress to stderr; writes JSON to --out.

With --load-threads N (N > 0), hnswlib is built a second time while N threads query its first
build one batch of queries after another (single-threaded knn_query calls, which release the GIL),
the same concurrent load the Rust harness puts on our first build while it rebuilds; the build
time under load and the load's throughput go to "loaded".

Inputs in --dir: base.f32 (n x dim), queries.f32 (nq x dim), gt.u32 (nq x k), raw little-endian.
"""
import argparse, json, os, resource, sys, threading, time

import numpy as np

# Passes per ef point; the fastest counts (the Rust harness does the same).
RUNS = 3


def recall(found, gt, k):
    return sum(len(set(f[:k]) & set(g)) for f, g in zip(found, gt)) / (k * len(gt))


def switches():
    """(voluntary, involuntary) context switches of this process so far, all threads."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_nvcsw, ru.ru_nivcsw


def since(s0):
    s1 = switches()
    return s1[0] - s0[0], s1[1] - s0[1]


# Queries per knn_query call of a load thread: long enough that Python's share is small.
LOAD_BATCH = 50


def with_load(search, queries, threads, work):
    """Runs work() while `threads` threads call search(batch) on consecutive query batches;
    returns (work's seconds, work's CPU seconds, queries answered during it). The work's CPU
    time is the process's less the load threads' own."""
    stop = threading.Event()
    served = [0] * threads
    load_cpu = [0.0] * threads

    def loop(t):
        c0 = time.thread_time()
        i = t * len(queries) // max(threads, 1)
        while not stop.is_set():
            lo = i % len(queries)
            batch = queries[lo:lo + LOAD_BATCH]
            search(batch)
            served[t] += len(batch)
            i += len(batch)
        load_cpu[t] = time.thread_time() - c0

    workers = [threading.Thread(target=loop, args=(t,)) for t in range(threads)]
    p0, s0 = time.process_time(), switches()
    for w in workers:
        w.start()
    t0 = time.perf_counter()
    work()
    secs = time.perf_counter() - t0
    stop.set()
    for w in workers:
        w.join()
    cpu = time.process_time() - p0 - sum(load_cpu)
    return secs, cpu, sum(served), since(s0)


def build_hnswlib(base, a):
    import hnswlib

    n, dim = base.shape
    p = hnswlib.Index(space="ip", dim=dim)
    p.init_index(max_elements=n, M=a.m, ef_construction=a.ef_construction, random_seed=1)
    p.set_num_threads(os.cpu_count() or 1)
    p.add_items(base, np.arange(n))
    return p


def run_hnswlib(base, queries, gt, a, out):
    import hnswlib  # noqa: F401 (ImportError here means: skip the library)

    t, c, s0 = time.perf_counter(), time.process_time(), switches()
    p = build_hnswlib(base, a)
    out["build_seconds"]["hnswlib"] = time.perf_counter() - t
    out["build_cpu_seconds"]["hnswlib"] = time.process_time() - c
    out["build_switches"]["hnswlib"] = since(s0)
    p.set_num_threads(1)
    for ef in a.ef:
        p.set_ef(max(ef, a.k))
        dt, cpu = float("inf"), float("inf")
        for _ in range(RUNS):
            f = []
            t, c = time.perf_counter(), time.thread_time()
            for q in queries:
                labels, _ = p.knn_query(q, k=a.k)
                f.append(labels[0])
            el = time.perf_counter() - t
            cpu = min(cpu, time.thread_time() - c)
            if el < dt:
                dt, found = el, f
        out["points"].append({"library": "hnswlib", "ef": ef, "recall": recall(found, gt, a.k),
                              "qps": len(queries) / dt, "cpu_qps": len(queries) / cpu})
        print(f"hnswlib ef={ef} {out['points'][-1]}", file=sys.stderr)
    if a.load_threads > 0:
        p.set_ef(max(a.load_ef, a.k))
        secs, cpu, served, sw = with_load(lambda b: p.knn_query(b, k=a.k, num_threads=1), queries,
                                      a.load_threads, lambda: build_hnswlib(base, a))
        out["loaded"]["hnswlib"] = {"build_seconds": secs, "build_cpu_seconds": cpu, "switches": sw,
                                    "threads": a.load_threads,
                                    "ef": a.load_ef, "queries": served, "qps": served / secs}
        print(f"hnswlib loaded build {out['loaded']['hnswlib']}", file=sys.stderr)


def build_rounds(base, queries, a):
    """--build-only: hnswlib built quiet, then again while --load-threads threads query the
    first build; wall and CPU seconds and context switches of each (for bench::contention)."""
    builds = []
    t, c, s0 = time.perf_counter(), time.process_time(), switches()
    p = build_hnswlib(base, a)
    sw = since(s0)
    builds.append({"library": "hnswlib", "round": 0, "loaded": False,
                   "wall_seconds": time.perf_counter() - t, "cpu_seconds": time.process_time() - c,
                   "voluntary_switches": sw[0], "involuntary_switches": sw[1], "load_qps": 0.0})
    p.set_ef(max(a.load_ef, a.k))
    secs, cpu, served, sw = with_load(lambda b: p.knn_query(b, k=a.k, num_threads=1), queries,
                                      a.load_threads, lambda: build_hnswlib(base, a))
    builds.append({"library": "hnswlib", "round": 0, "loaded": True, "wall_seconds": secs,
                   "cpu_seconds": cpu, "voluntary_switches": sw[0], "involuntary_switches": sw[1],
                   "load_qps": served / secs})
    return builds


def run_faiss(base, queries, gt, a, out):
    import faiss

    n, dim = base.shape
    idx = faiss.IndexHNSWFlat(dim, a.m, faiss.METRIC_INNER_PRODUCT)
    idx.hnsw.efConstruction = a.ef_construction
    faiss.omp_set_num_threads(os.cpu_count() or 1)
    t, c = time.perf_counter(), time.process_time()
    idx.add(base)
    out["build_seconds"]["faiss-hnsw"] = time.perf_counter() - t
    out["build_cpu_seconds"]["faiss-hnsw"] = time.process_time() - c
    faiss.omp_set_num_threads(1)
    for ef in a.ef:
        idx.hnsw.efSearch = max(ef, a.k)
        dt, cpu = float("inf"), float("inf")
        for _ in range(RUNS):
            f = []
            t, c = time.perf_counter(), time.thread_time()
            for q in queries:
                _, labels = idx.search(q.reshape(1, -1), a.k)
                f.append(labels[0])
            el = time.perf_counter() - t
            cpu = min(cpu, time.thread_time() - c)
            if el < dt:
                dt, found = el, f
        out["points"].append({"library": "faiss-hnsw", "ef": ef, "recall": recall(found, gt, a.k),
                              "qps": len(queries) / dt, "cpu_qps": len(queries) / cpu})
        print(f"faiss ef={ef} {out['points'][-1]}", file=sys.stderr)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", required=True)
    ap.add_argument("--dim", type=int, required=True)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--m", type=int, default=16)
    ap.add_argument("--ef-construction", type=int, default=200)
    ap.add_argument("--ef", type=lambda s: [int(x) for x in s.split(",")], default=[16, 32, 64, 128])
    ap.add_argument("--load-threads", type=int, default=0)
    ap.add_argument("--load-ef", type=int, default=64)
    ap.add_argument("--build-only", action="store_true",
                    help="only time hnswlib builds, quiet and under --load-threads (no gt needed)")
    ap.add_argument("--skip", default="", help="comma-separated libraries not to run (faiss, hnswlib)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    base = np.fromfile(os.path.join(a.dir, "base.f32"), dtype="<f4").reshape(-1, a.dim)
    queries = np.fromfile(os.path.join(a.dir, "queries.f32"), dtype="<f4").reshape(-1, a.dim)
    if a.build_only:
        with open(a.out, "w") as f:
            json.dump({"builds": build_rounds(base, queries, a)}, f, indent=1)
        return
    gt = np.fromfile(os.path.join(a.dir, "gt.u32"), dtype="<u4").reshape(len(queries), a.k).tolist()
    out = {"build_seconds": {}, "build_cpu_seconds": {}, "build_switches": {}, "loaded": {},
           "points": [], "missing": []}
    for name, fn in (("hnswlib", run_hnswlib), ("faiss", run_faiss)):
        if name in a.skip.split(","):
            continue
        try:
            fn(base, queries, gt, a, out)
        except ImportError as e:
            out["missing"].append(name)
            print(f"skipping {name}: {e}", file=sys.stderr)
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
