"""Processor seconds of a Dask LocalCluster (two workers, one thread each) per Dask setting, in the caller's process
(client, scheduler, nannies; per thread) and in the workers (per thread), over a period: idle, 100 tasks of 0.2 s
(``load``), or the caller's main thread busy with Python (``main``); ``pool`` instead of a mode: conecal's pool.

    python benchmarks/dask_overhead.py idle 10 '{"distributed.admin.tick.interval": "100ms"}'
    python benchmarks/dask_overhead.py load 0 '{}'
    python benchmarks/dask_overhead.py pool load 0

The settings are applied on top of :data:`conecal.parallel.DASK_WORKER_CONFIG` (its values then, as stored in
docs/benchmarks/dask_overhead.txt; give the old tick, ``"20ms"``, to compare with the new default).
"""
import json, os, sys, threading, time
from pathlib import Path
import dask, distributed
from conecal.parallel import DASK_WORKER_CONFIG, map_ordered

def cpu_self():
    t = os.times(); return t.user + t.system

def threads():
    out = {}
    names = {t.native_id: t.name for t in threading.enumerate()}
    for d in Path("/proc/self/task").iterdir():
        try:
            f = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except FileNotFoundError:
            continue
        out[f"{names.get(int(d.name), '?')}:{d.name}"] = (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    return out

def busy(x):
    # about 0.2 s of Python work, like a chunk of images
    t = time.process_time()
    s = 0
    while time.process_time() - t < 0.2:
        s += sum(range(1000))
    return s

def main_thread_work(seconds):
    """Pure Python work in the caller: how much gets done in `seconds`"""
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        sum(range(1000)); n += 1
    return n

def workload(mode, secs, executor):
    """What the caller does over the measured period: sleep (idle), Python work of its own (main; returns how
    much), or 100 tasks of 0.2 s on the executor (load: 10 s of work for two workers)."""
    if mode == "idle":
        time.sleep(secs)
    elif mode == "main":
        return main_thread_work(secs)
    elif mode == "load":
        list(map_ordered(busy, range(100), executor=executor, chunksize=1))
    return None

def run(cfg, mode, secs):
    with dask.config.set({**DASK_WORKER_CONFIG, **cfg}), distributed.LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None, silence_logs=40) as cluster, \
            distributed.Client(cluster) as client:
        ex = client.get_executor()
        list(map_ordered(busy, range(8), executor=ex, chunksize=1))  # warm
        time.sleep(1)
        wt0 = client.run(threads); w0 = client.run(cpu_self); c0 = cpu_self(); th0 = threads(); t0 = time.perf_counter()
        extra = workload(mode, secs, ex)
        wall = time.perf_counter() - t0
        c1 = cpu_self(); th1 = threads(); w1 = client.run(cpu_self); wt1 = client.run(threads)
        wth = {}
        for a in wt1:
            for k in wt1[a]:
                d = wt1[a][k] - wt0[a].get(k, 0)
                if d > 0.01:
                    name = k.split(":")[0]
                    wth[name] = round(wth.get(name, 0) + d, 2)
        thd = {k: round(th1[k] - th0.get(k, 0), 2) for k in th1 if th1[k] - th0.get(k, 0) > 0.01}
        return {"wall": round(wall, 2), "caller": round(c1 - c0, 2), "workers": round(sum(w1[k] - w0[k] for k in w1), 2),
                "threads": thd, "worker_threads": wth, "main_work": extra}

def nocluster(mode, secs):
    from conecal.parallel import process_pool
    with process_pool(2) as pool:
        list(map_ordered(busy, range(8), executor=pool, chunksize=1))
        c0 = cpu_self(); t0 = time.perf_counter()
        extra = workload(mode, secs, pool)
        return {"wall": round(time.perf_counter() - t0, 2), "caller": round(cpu_self() - c0, 2), "main_work": extra}

if __name__ == "__main__":
    if sys.argv[1] == "pool":
        print(json.dumps({"mode": "pool-" + sys.argv[2], **nocluster(sys.argv[2], float(sys.argv[3]))}), flush=True)
        sys.exit()
    mode, secs = sys.argv[1], float(sys.argv[2])
    cfg = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
    print(json.dumps({"mode": mode, "cfg": cfg, **run(cfg, mode, secs)}), flush=True)
