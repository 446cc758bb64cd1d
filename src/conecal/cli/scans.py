"""``conecal scan-from``: a ``conecal/scan@1`` manifest from a scanner's own files (Nikon, Bruker, NXtomo, TIFFs)."""

from __future__ import annotations

from pathlib import Path

from conecal.cli.common import refuse_overwrite
from conecal.io.jsonfile import read_json, write_json_atomic
from conecal.io.vendors import scan_from

__all__ = ["register", "cmd_scan_from"]

DESCRIPTION = """\
Write a conecal/scan@1 manifest that points at the scanner's own image files (no copies; paths
relative to the manifest), with the detector, the stage angles mapped to conecal's convention,
flat and dark where the vendor stores them, and the vendor's nominal geometry under "nominal"
(a start for the calibration, and a reference for `conecal compare` and the report).
SOURCE is a Nikon/Waygate .xtekct file, a Bruker SkyScan .log file, an NXtomo file, a folder
of TIFFs or one multi-page TIFF (then --angles-deg and --pixel-pitch-mm are needed).
The manifest may be written anywhere: written outside the data's folder (data on a read-only
share) it records that folder as "data_root" and names the images relative to it.
docs/vendors.md states which keys are read and how each vendor's frame maps to conecal's."""


def cmd_scan_from(args) -> int:
    """Read the vendor's files and write the manifest."""
    out = Path(args.output)
    refuse_overwrite([out], [args.source, args.phantom])
    phantom = read_json(args.phantom, "phantom file") if args.phantom else None
    manifest = scan_from(args.source, phantom=phantom, angles_deg=args.angles_deg, pixel_pitch_mm=args.pixel_pitch_mm,
                         reference_px=args.reference_px, manifest_dir=out.parent if str(out.parent) else Path("."))
    write_json_atomic(out, manifest)
    if not args.quiet:
        n = len(manifest.get("images", []))
        print(f"wrote {out}: {n} images" + ("" if phantom else "; no --phantom: an object scan (calibrate takes "
                                                   "the detector's pose from the projections; a phantom scan needs --phantom)"))
        if "data_root" in manifest:
            print(f"note: the images are named relative to data_root {manifest['data_root']} (the data's folder)")
        for note in (manifest.get("vendor") or {}).get("notes", []):
            print(f"note: {note}")
    return 0


def register(sub) -> None:
    """Add ``scan-from`` to the subparsers."""
    s = sub.add_parser("scan-from", help="a scan manifest from a scanner's files (Nikon, Bruker, NXtomo, TIFFs)",
                       description=DESCRIPTION)
    s.add_argument("source", help=".xtekct, .log, NXtomo file, a folder of TIFFs or a multi-page TIFF")
    s.add_argument("-o", "--output", required=True, help="the manifest to write (scan.json)")
    s.add_argument("--phantom", help="phantom description (conecal phantom ... -o PHANTOM.json)")
    s.add_argument("--angles-deg", help="TIFFs: stage angles, 'a,b,c' or 'start:stop:step' (conecal's sense)")
    s.add_argument("--pixel-pitch-mm", help="TIFFs: the pixel pitch, P or ROW,COL")
    s.add_argument("--reference-px", help="TIFFs: the reference pixel ROW,COL (default: the centre)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_scan_from)
