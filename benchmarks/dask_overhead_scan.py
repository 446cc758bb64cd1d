"""One calibrate_scan of bench_executors' 3600-view scan (simulated once into $TMPDIR/conecal-dask-overhead) on
conecal's pool or a Dask LocalCluster (warmed by a 36-view calibration), with stage times, the caller's processor
time per thread and the workers' processor time.

    python benchmarks/dask_overhead_scan.py pool
    python benchmarks/dask_overhead_scan.py dask '{"distributed.admin.tick.interval": "20ms"}'
    py-spy record --rate 100 --format raw --threads --nonblocking -o dask.raw -- python benchmarks/dask_overhead_scan.py dask
"""
import json, sys, tempfile, time
from pathlib import Path
sys.path.insert(0, str(Path(__file__).parent))
import bench_executors as B
from dask_overhead import threads, cpu_self
from conecal.calibration.scan_calibration import calibrate_scan
from conecal.parallel import DASK_WORKER_CONFIG, process_pool

HERE = Path(tempfile.gettempdir()) / "conecal-dask-overhead"
def manifests():
    HERE.mkdir(exist_ok=True)
    out = []
    for name, n in (("scan", 3600), ("warm", 36)):
        f = HERE / name / "done"
        if not f.exists():
            m = B.simulate(HERE / name, 128, n, 4); f.write_text(m)
        out.append(f.read_text())
    return out

def one(executor, manifest, wcpu):
    w0 = wcpu(); th0 = threads(); c0 = cpu_self(); t0 = time.perf_counter()
    cal = calibrate_scan(manifest, executor=executor, progress=False)
    wall = time.perf_counter() - t0; c1 = cpu_self(); th1 = threads(); w1 = wcpu()
    return {"wall": round(wall, 2), "stages": {k: round(v, 2) for k, v in cal.seconds.items()},
            "caller": round(c1 - c0, 2), "workers": round(w1 - w0, 2),
            "threads": {k: round(th1[k] - th0.get(k, 0), 2) for k in th1 if th1[k] - th0.get(k, 0) > 0.05}}

if __name__ == "__main__":
    man, warm = manifests()
    if sys.argv[1] == "sim":
        sys.exit()
    cfg = json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}
    if sys.argv[1] == "pool":
        with process_pool(2) as pool:
            calibrate_scan(warm, executor=pool, progress=False)
            pcpu = lambda: sum(v[1] for v in B.pool_state(pool, 2).values())
            r = one(pool, man, pcpu)
    else:
        import dask, distributed
        with dask.config.set({**DASK_WORKER_CONFIG, **cfg}), distributed.LocalCluster(
                n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None, silence_logs=40) as cluster, \
                distributed.Client(cluster) as client:
            calibrate_scan(warm, executor=client.get_executor(), progress=False)
            r = one(client.get_executor(), man, lambda: sum(client.run(cpu_self).values()))
    print(json.dumps({"run": sys.argv[1], "cfg": cfg, **r}), flush=True)
