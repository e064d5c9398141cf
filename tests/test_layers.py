"""The project's floors: each imports only the floors beneath it (read from the source with ast,
function-level imports included, so a lazy import cannot hide a wrong direction)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The engine and the rest of pipeline's top floor.
TOP_FLOOR = (
    "pipeline.engine",
    "pipeline.runner",
    "pipeline.cli",
    "pipeline.stats",
    "pipeline.inspect",
    "pipeline.synthetic",
)


def imported_modules(path: Path) -> set[str]:
    """Every module an import statement in the file names (absolute imports)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def project_imports(folder: str) -> dict[str, set[str]]:
    """file -> the project modules it imports, for every .py file under folder."""
    found = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        names = imported_modules(path)
        found[str(path.relative_to(ROOT))] = {
            n for n in names if n.split(".")[0] in ("pipeline", "stages", "model", "schemas")
        }
    return found


def _partial(name: str, allowed: tuple[str, ...]) -> bool:
    """Whether name only shares a prefix with the allowed modules (pipeline.iox for pipeline.io)."""
    return not any(name == a or name.startswith(a + ".") for a in allowed)


def offending(folder: str, allowed: tuple[str, ...]) -> dict[str, list[str]]:
    """file -> the project imports that lie outside the allowed module prefixes."""
    bad = {}
    for file, names in project_imports(folder).items():
        wrong = sorted(
            n for n in names if not any(n == a or n.startswith(a + ".") for a in allowed)
        )
        if wrong:
            bad[file] = wrong
    return bad


def test_geometry_imports_only_configuration() -> None:
    assert project_imports("pipeline/geometry"), "no geometry modules found"
    assert offending("pipeline/geometry", ("pipeline.geometry", "pipeline.config")) == {}


def test_io_imports_no_engine_stage_or_model() -> None:
    allowed = ("pipeline.io", "pipeline.geometry", "pipeline.config", "pipeline.__version__",
               "pipeline", "schemas")  # fmt: skip
    bad = offending("pipeline/io", allowed)
    assert bad == {}
    # `pipeline` alone is allowed for its __version__, never a top-floor module through it.
    for names in project_imports("pipeline/io").values():
        assert not any(n.startswith(TOP_FLOOR) for n in names)


def test_stages_import_no_engine_or_model() -> None:
    allowed = ("stages", "pipeline.geometry", "pipeline.io", "pipeline.config", "schemas")
    assert offending("stages", allowed) == {}


def test_schemas_import_nothing_above_configuration() -> None:
    assert offending("schemas", ("schemas",)) == {}


@pytest.mark.parametrize("folder", ["pipeline/geometry", "pipeline/io", "stages", "schemas"])
def test_lower_floors_never_import_the_model(folder: str) -> None:
    for file, names in project_imports(folder).items():
        assert not any(n.startswith("model") for n in names), file


def test_nothing_in_pipeline_imports_the_model() -> None:
    for file, names in project_imports("pipeline").items():
        assert not any(n == "model" or n.startswith("model.") for n in names), file


#: model's floors, in the order of the flow: each imports only itself and the floors before it
#: (pipeline, stages and schemas below them all). data and network share a floor and never import
#: each other.
MODEL_GROUND = ("model.config", "model.flags", "model.metrics")
MODEL_FLOORS = {
    "model/metrics": MODEL_GROUND,
    "model/data": (*MODEL_GROUND, "model.data"),
    "model/network": (*MODEL_GROUND, "model.network"),
    "model/training": (*MODEL_GROUND, "model.data", "model.network", "model.training"),
    "model/prediction": (
        *MODEL_GROUND,
        "model.data",
        "model.network",
        "model.training",
        "model.prediction",
    ),  # fmt: skip
    "model/evaluation": (
        *MODEL_GROUND,
        "model.data",
        "model.network",
        "model.training",
        "model.prediction",
        "model.evaluation",
    ),  # fmt: skip
}
BELOW_THE_MODEL = ("pipeline", "stages", "schemas")


@pytest.mark.parametrize("folder", sorted(MODEL_FLOORS))
def test_model_floors_follow_the_flow(folder: str) -> None:
    assert project_imports(folder), f"no modules in {folder}"
    assert offending(folder, (*MODEL_FLOORS[folder], *BELOW_THE_MODEL)) == {}


def test_the_model_ground_imports_no_step() -> None:
    for name in ("config", "flags"):
        names = imported_modules(ROOT / "model" / f"{name}.py")
        assert not [n for n in names if n.startswith("model.") and not n.startswith(MODEL_GROUND)]


def test_every_model_module_sits_on_a_floor() -> None:
    loose = {p.name for p in (ROOT / "model").glob("*.py")}
    assert loose == {"__init__.py", "__main__.py", "cli.py", "config.py", "flags.py"}


def test_the_model_uses_no_top_floor_module_of_the_pipeline() -> None:
    """Figures and readers take geometry and io from pipeline, never its commands (inspect)."""
    for file, names in project_imports("model").items():
        assert not [n for n in names if n.startswith(TOP_FLOOR)], file
