"""The per-image stages on any executor: one process, conecal's pool, a Dask cluster of worker processes.

The geometry must be the same, to the last bit, on every executor: each image's work is a
function of its path and a few parameters, wherever it runs.
"""

import os
from pathlib import Path

import numpy as np
import pytest

from conecal.calibration.scan_calibration import calibrate_scan
from conecal.imaging.fields import ImageSource, open_beam
from conecal.imaging.simulate import simulate_phantom_scan
from conecal.io.images import write_tiff
from conecal.io.scan import load_scan
from conecal.model.designs import helix
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.parallel import DASK_WORKER_CONFIG, map_ordered

TRUTH = ScannerGeometry.from_deg(beta_deg=0.3, gamma_deg=-0.5, source_mm=(250.0, 0.5), detector_ref_mm=(-450.0, 0.4, -0.3))


@pytest.fixture(scope="module")
def small_scan(tmp_path_factory):
    folder = tmp_path_factory.mktemp("helix")
    simulate_phantom_scan(folder, TRUTH, DetectorGrid.centred((128, 128), 1.2),
                          helix(4, radius_mm=12.0, height_mm=30.0, ball_radius_mm=1.5), (0.5, -0.4, 0.3), np.eye(3),
                          np.arange(12) * 30.0, seed=3, workers=1)
    return folder


@pytest.fixture(scope="module")
def one_process(small_scan):
    return calibrate_scan(small_scan, progress=False, workers=1)


def _same(a, b) -> None:
    """The same geometry to the last bit, from the same markers."""
    assert np.array_equal(np.asarray(a.geometry.omega), np.asarray(b.geometry.omega))
    assert a.measurements.to_dict()["views"] == b.measurements.to_dict()["views"]


def test_one_process_finds_the_truth(one_process):
    assert abs(one_process.geometry.D_mm - TRUTH.D_mm) < 5 * one_process.result.std["sdd_mm"]


def test_builtin_pool_same_geometry(small_scan, one_process):
    _same(one_process, calibrate_scan(small_scan, progress=False, workers=2))


def test_dask_cluster_same_geometry(small_scan, one_process):
    import dask
    import distributed

    with dask.config.set(DASK_WORKER_CONFIG), distributed.LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None, silence_logs=40) as cluster, \
            distributed.Client(cluster) as client:
        result = calibrate_scan(small_scan, progress=False, executor=client.get_executor())
        pids = client.run(os.getpid)
        profiled = client.run(lambda: dask.config.get("distributed.worker.profile.enabled"))
        ticks = client.run(lambda: dask.config.get("distributed.admin.tick.interval"))
    assert len(set(pids.values()) | {os.getpid()}) == 3  # two worker processes, neither this one
    assert not any(profiled.values())  # conecal's settings reach the workers
    assert set(ticks.values()) == {DASK_WORKER_CONFIG["distributed.admin.tick.interval"]}
    _same(one_process, result)


def test_mpi_pool_same_geometry(small_scan, one_process):
    from mpi4py.futures import MPIPoolExecutor

    with MPIPoolExecutor(max_workers=2) as ex:
        mpi = calibrate_scan(small_scan, progress=False, executor=ex)
    _same(one_process, mpi)


def test_tasks_carry_paths_not_images(small_scan):
    """What goes to a worker is small: the search and a path, whatever the image's size."""
    import pickle

    from conecal.calibration.from_images import detect_scan

    sent = []

    class Recording:
        def submit(self, fn, *args):
            from concurrent.futures import Future

            sent.append(len(pickle.dumps((fn, args))))
            f = Future()
            f.set_result(fn(*args))
            return f

    detect_scan(small_scan, executor=Recording())
    assert len(sent) >= 2 * 12  # both stages went through the executor, an image a task
    assert max(sent) < 30_000  # paths and parameters; one 128 x 128 image alone is 131 kB


def test_open_beam_follows_its_file(tmp_path):
    """A worker that serves a flat which is then rewritten reads the new one (the cache is keyed by the file)."""
    flat = tmp_path / "flat.tif"
    write_tiff(flat, np.full((4, 4), 1000, dtype=np.uint16))
    src = ImageSource(shape=(4, 4), flat=flat)
    assert open_beam(src).I0 == 1000.0
    write_tiff(flat, np.full((4, 4), 2000, dtype=np.uint16))

    os.utime(flat, ns=(1, 10**18))  # a new modification time even on a coarse clock
    assert open_beam(src).I0 == 2000.0


def test_map_ordered_keeps_the_order_on_an_executor():
    from concurrent.futures import ThreadPoolExecutor

    seen = []
    with ThreadPoolExecutor(3) as ex:
        out = list(map_ordered(abs, range(-40, 0), executor=ex, chunksize=3, bar=type("B", (), {
            "update": lambda self, n=1: seen.append(n)})()))
    assert out == list(range(40, 0, -1))
    assert sum(seen) == 40


def test_a_task_is_named_without_walking_its_items():
    """A Dask client names a task by a hash of its arguments unless they name themselves: a chunk does, afresh
    each time (a task reads files: no two are the same computation), and never looks at its items."""
    import pickle

    from dask.base import tokenize

    from conecal.parallel import Chunk, run_chunk

    class Costly:
        def __dask_tokenize__(self):
            raise AssertionError("the items were walked")

    chunk = Chunk([Costly(), Costly()])
    assert tokenize(run_chunk, abs, chunk) != tokenize(run_chunk, abs, chunk)
    assert run_chunk(abs, pickle.loads(pickle.dumps(Chunk([-1, 2, -3])))) == [1, 2, 3]


def test_scan_read_once(small_scan, monkeypatch):
    """calibrate_scan takes the scan as read: its manifest is not read again."""
    import conecal.io.scan as scan_module

    scan = load_scan(small_scan)
    calls = []
    real = scan_module.read_json
    monkeypatch.setattr(scan_module, "read_json", lambda *a, **k: calls.append(a) or real(*a, **k))
    cal = calibrate_scan(scan, progress=False, workers=1)
    assert calls == [] and cal.scan is scan
    assert Path(cal.scan.path).name == "scan.json"


def test_cli_reads_the_manifest_once(small_scan, tmp_path, monkeypatch, capsys):
    """``conecal calibrate SCAN --report --history`` parses the manifest once."""
    import conecal.io.jsonfile as jsonfile
    from conecal.cli import main

    manifest = str(small_scan / "scan.json")
    parsed = []
    real = jsonfile.parse_json_text
    monkeypatch.setattr(jsonfile, "parse_json_text", lambda text, where="", *a, **k: (parsed.append(str(where)),
                                                                                     real(text, where, *a, **k))[1])
    code = main(["calibrate", manifest, "-o", str(tmp_path / "g.json"), "--report", str(tmp_path / "r.html"),
                 "--history", str(tmp_path / "h.sqlite"), "--scanner", "lab", "--quiet", "--workers", "1"])
    assert code == 0, capsys.readouterr().err
    assert parsed.count(manifest) == 1


def test_workers_and_executor_exclude_each_other(small_scan):
    from concurrent.futures import ThreadPoolExecutor

    from conecal.errors import ConecalError

    with ThreadPoolExecutor(1) as ex, pytest.raises(ConecalError, match="exclude each other"):
        calibrate_scan(small_scan, progress=False, executor=ex, workers=2)
