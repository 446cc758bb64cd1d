"""The floors of docs/architecture.md hold: a module imports only from the floors below it.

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
