"""The floors of docs/architecture.md hold (a module imports only from the floors below it), and the
registries let a new phantom kind or scanner reader be added in one place.

The layers contract lives in pyproject.toml (``[tool.importlinter]``); import-linter checks it
against the import graph of the source, so an import that climbs a floor fails the suite.
"""

from pathlib import Path
import tomllib

from importlinter.cli import lint_imports

import conecal

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = ROOT / "pyproject.toml"


def _layers() -> list[str]:
    config = tomllib.loads(PYPROJECT.read_text())["tool"]["importlinter"]
    (contract,) = [c for c in config["contracts"] if c["type"] == "layers"]
    return [room.strip() for layer in contract["layers"] for room in layer.split("|")]


def test_no_import_climbs_a_floor(capsys):
    code = lint_imports(config_filename=str(PYPROJECT), no_cache=True, no_logo=True)
    assert code == 0, capsys.readouterr().out


def test_every_room_stands_on_a_floor():
    """A new module or package of conecal is placed in the contract, not left outside its checks."""
    package = Path(conecal.__file__).parent
    rooms = {p.stem for p in package.glob("*.py")} | {p.name for p in package.iterdir() if (p / "__init__.py").is_file()}
    rooms -= {"__init__", "__main__"}
    assert rooms == set(_layers())


def test_a_new_phantom_kind_is_one_class(monkeypatch):
    """A class that follows the Phantom protocol, registered, is read from files and placed by the simulation."""
    from dataclasses import dataclass

    import numpy as np

    from conecal.imaging.simulate import phantom_points
    from conecal.io.formats import parse_phantom
    from conecal.model.phantoms import PHANTOM_KINDS, phantom_from_spec

    @dataclass(frozen=True)
    class Pair:
        half_mm: float
        kind = "pair"
        labels = ("a", "b")
        coordinates_known = True
        labelling = "views"
        spec_hint = "'pair' (with half_mm)"

        def placed_points(self, center_mm, R_phantom2scanner):
            A, c = np.asarray(R_phantom2scanner, float), np.asarray(center_mm, float)
            return {"a": c + A @ [self.half_mm, 0, 0], "b": c - A @ [self.half_mm, 0, 0]}

        def to_spec(self):
            return {"kind": "pair", "half_mm": self.half_mm}

        @classmethod
        def from_spec(cls, spec, src="phantom", labels=()):
            return cls(float(spec["half_mm"]))

    monkeypatch.setitem(PHANTOM_KINDS, "pair", Pair)
    assert parse_phantom({"kind": "pair", "half_mm": 5.0}) == Pair(5.0)
    assert phantom_from_spec(Pair(2.0).to_spec()) == Pair(2.0)
    ph, pts, marker = phantom_points({"kind": "pair", "half_mm": 5.0, "marker": "ball"}, (0, 0, 3.0), np.eye(3))
    assert ph == Pair(5.0) and marker.kind == "ball"
    assert np.allclose(pts["a"], [5, 0, 3]) and np.allclose(pts["b"], [-5, 0, 3])


def test_a_new_scanner_reader_is_one_registration(tmp_path):
    """scan_from picks a registered reader by its suffix, or by the file's first bytes."""
    from conecal.io.vendors import scan_from
    from conecal.io.vendors.common import READERS, VendorReader, register_reader

    def read(path, *, phantom=None, manifest_dir=None):
        return {"read": path.name, "phantom": phantom}

    reader = register_reader(VendorReader("Fake", read, (".fake",), lambda head: head.startswith(b"fakescan")))
    try:
        (tmp_path / "a.fake").write_text("anything")
        (tmp_path / "b.dat").write_text("FAKESCAN v1")
        assert scan_from(tmp_path / "a.fake", phantom={"kind": "point"}) == {"read": "a.fake",
                                                                              "phantom": {"kind": "point"}}
        assert scan_from(tmp_path / "b.dat")["read"] == "b.dat"
    finally:
        READERS.remove(reader)
