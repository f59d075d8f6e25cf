"""coopenv's modules sit in layers (docs/architecture.md) and import only from their own layer or below; every
module has a layer, so a new one must be placed."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# Bottom up, as docs/architecture.md draws them.
LAYERS = [
    # messages, conditions, scoring and other parts that know nothing of the rest of coopenv
    {"comm", "conditions", "quality", "rewards", "episode_cache", "lidar", "cluster", "oracle", "tracks", "medium"},
    # where frames come from, the detectors, what an agent observes
    {"sources", "sources.base", "sources.registry", "sources.highway", "sources.replay", "sources.scenarios",
     "sources.layouts", "sources.pedestrians", "sources.drivers", "sources.frame_assembly", "backends",
     "observation"},
    # the step's stages and the settings
    {"channel", "config", "baselines", "render", "infos"},
    # the environment
    {"coop_perception"},
    # views of it and tools on top
    {"", "gym_env", "clairvoyant", "export", "coop_synth", "cli"},
]


def _modules() -> dict[str, Path]:
    modules = {}
    for path in (ROOT / "coopenv").rglob("*.py"):
        parts = list(path.relative_to(ROOT / "coopenv").with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def _imports(path: Path, known: set[str]) -> set[str]:
    """The coopenv modules ``path`` imports, anywhere in it (imports inside functions count)."""
    def resolve(name: str) -> str | None:
        if name != "coopenv" and not name.startswith("coopenv."):
            return None
        inner = name.removeprefix("coopenv").removeprefix(".")
        while inner not in known and "." in inner:
            inner = inner.rsplit(".", 1)[0]
        return inner if inner in known else ""

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(resolve(a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            # "from p import name": the submodule p.name if there is one, else p itself
            found.update(resolve(f"{node.module}.{a.name}") if f"{node.module}.{a.name}".removeprefix("coopenv.")
                         in known else resolve(node.module) for a in node.names)
    return found - {None}


def test_every_module_has_a_layer():
    placed = set().union(*LAYERS)
    assert sorted(set(_modules()) - placed) == []
    assert sorted(placed - set(_modules())) == []


def test_no_module_imports_from_a_layer_above_its_own():
    layer = {name: k for k, names in enumerate(LAYERS) for name in names}
    modules = _modules()
    against = [f"coopenv.{name or '__init__'} -> coopenv.{other}" for name, path in sorted(modules.items())
               for other in sorted(_imports(path, set(modules))) if other != name and layer[other] > layer[name]]
    assert against == []
