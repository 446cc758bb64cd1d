"""``conecal compare`` of an RTK XML round trip: the whole command, cold, against loading itk-rtk alone.

Issue 13 found ``conecal compare geo.xml geometry.json`` on good input taking more than 60 s:
the profile (``python -m cProfile``) put nearly all of it in loading itk-rtk's 179 extension
modules to read the XML. compare now reads the XML itself
(:func:`conecal.toolkits.export.rtk_xml_matrices`); this prints the command's wall time, the
wall time of reading the same file through itk-rtk (what compare did before), and their ratio,
each the median of ``--repeat`` cold runs in a new process.

Run: python benchmarks/bench_compare.py [--views 360] [--repeat 3] > docs/benchmarks/compare.txt
"""

import argparse
import datetime
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from conecal.io.formats import save_geometry
from conecal.model.section7 import section7_geometry


def _wall(argv) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=360)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    py = sys.executable
    with tempfile.TemporaryDirectory() as d:
        geo, xml = Path(d) / "geometry.json", Path(d) / "geo.xml"
        save_geometry(geo, section7_geometry())
        subprocess.run([py, "-m", "conecal", "export", str(geo), "--to", "rtk", "--shape", "1536,1536",
                        "--angles-deg", f"0:360:{360 / args.views:g}", "-o", str(xml)], check=True,
                       stdout=subprocess.DEVNULL)
        compare = [py, "-m", "conecal", "compare", str(xml), str(geo), "--shape", "1536,1536"]
        through_itk = [py, "-c", f"from conecal.toolkits.export import read_rtk_xml; read_rtk_xml({str(xml)!r})"]
        t_compare = statistics.median(_wall(compare) for _ in range(args.repeat))
        t_itk = statistics.median(_wall(through_itk) for _ in range(args.repeat))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()
    print(f"# conecal {commit}, {datetime.date.today()}, {platform.machine()} {platform.processor() or ''}, "
          f"{os.cpu_count()} cpus, Python {platform.python_version()} (a machine shared with other jobs)")
    print(f"# RTK XML of {args.views} views, median of {args.repeat} cold runs each (seconds, wall)")
    print(f"{'conecal compare geo.xml geometry.json (whole command)':<58s} {t_compare:8.2f}")
    print(f"{'reading geo.xml through itk-rtk alone (before issue 13)':<58s} {t_itk:8.2f}")
    print(f"{'ratio':<58s} {t_itk / t_compare:8.1f}")


if __name__ == "__main__":
    main()
