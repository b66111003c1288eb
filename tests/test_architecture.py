"""Imports run one way: commands -> experiments and benchmarks -> training -> policy -> model and envs ->
base utilities, read from every import statement of the source (module and function level, absolute and
relative), so no lazy import hides an upward edge."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Source folder of each installed package (setup.cfg's package_dir).
SOURCES = {"sb3_worldvln": ROOT / "sb3_worldvln", "sb3_worldvln.envs": ROOT / "envs"}

# Layer -> (rank, package prefixes); a prefix covers the module of that name and its sub-modules. A module
# may import its own layer or a lower rank: model and envs share a rank and import neither each other.
LAYERS: dict[str, tuple[int, tuple[str, ...]]] = {
    "commands": (5, ("sb3_worldvln.cli", "sb3_worldvln.commands")),
    "experiments": (4, ("sb3_worldvln.experiments", "sb3_worldvln.bench")),
    "training": (3, ("sb3_worldvln.sft", "sb3_worldvln.grpo", "sb3_worldvln.evaluation", "sb3_worldvln.bc",
                     "sb3_worldvln.average", "sb3_worldvln.checkpoints",
                     "sb3_worldvln.episodes", "sb3_worldvln.distributed", "sb3_worldvln.data_parallel")),
    "policy": (2, ("sb3_worldvln.policy", "sb3_worldvln.features", "sb3_worldvln.distributions",
                   "sb3_worldvln.vocabulary", "sb3_worldvln.mlp_baseline", "sb3_worldvln.env_util")),
    "model": (1, ("sb3_worldvln.model",)),
    "envs": (1, ("sb3_worldvln.envs",)),
    "base": (0, ("sb3_worldvln.io", "sb3_worldvln.errors", "sb3_worldvln.data_files", "sb3_worldvln.config_args",
                  "sb3_worldvln.devices", "sb3_worldvln.pretrained")),
}
# The package itself (not a prefix: it would cover every module): the env ids, and GRPO and make_vec_env
# on first use, so it sits with training.
FACADE = ("sb3_worldvln", "training")
# Imports a layer never makes, first-party or not (prefixes).
FORBIDDEN = {
    "sb3_worldvln.model": ("sb3_worldvln.envs", "stable_baselines3", "gymnasium"),
    "sb3_worldvln.envs": ("sb3_worldvln.model", "sb3_worldvln.policy", "sb3_worldvln.features"),
}


def _covers(prefix: str, module: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def layer_of(module: str) -> str | None:
    """The layer of a first-party module (the longest matching prefix), or None."""
    if module == FACADE[0]:
        return FACADE[1]
    matches = [(len(prefix), layer) for layer, (_, prefixes) in LAYERS.items() for prefix in prefixes
               if _covers(prefix, module)]
    return max(matches)[1] if matches else None


def module_files() -> dict[str, Path]:
    """Every first-party module name -> its source file."""
    files = {}
    for package, folder in SOURCES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            files[".".join((package, *parts))] = path
    return files


def imports_of(module: str, path: Path, known: set[str]) -> set[str]:
    """Absolute names of what ``path`` (the source of ``module``) imports anywhere in the file; ``from P
    import name`` counts as ``P.name`` where that is a module in ``known``, else as ``P``."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            source = node.module
            if node.level:
                base = package.rsplit(".", node.level - 1)[0]
                source = f"{base}.{node.module}" if node.module else base
            found.update(f"{source}.{alias.name}" if f"{source}.{alias.name}" in known else source
                         for alias in node.names)
    return found


def import_graph() -> dict[str, set[str]]:
    files = module_files()
    return {module: imports_of(module, path, set(files)) for module, path in files.items()}


def unclassified(modules) -> list[str]:
    layers = ", ".join(LAYERS)
    return [f"{module} is in no layer: add its package prefix to one of LAYERS ({layers}) in "
            "tests/test_architecture.py" for module in sorted(modules) if layer_of(module) is None]


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """One line per first-party import that goes to a higher rank, or sideways to another layer."""
    bad = []
    for module, targets in sorted(graph.items()):
        layer = layer_of(module)
        for target in sorted(t for t in targets if _covers("sb3_worldvln", t)):
            target_layer = layer_of(target)
            if target_layer != layer and (target_layer is None or LAYERS[target_layer][0] >= LAYERS[layer][0]):
                bad.append(f"{module} ({layer}) imports {target} ({target_layer})")
    return bad


def forbidden_imports(graph: dict[str, set[str]]) -> list[str]:
    return [f"{module} imports {target}" for module, targets in sorted(graph.items())
            for owner, banned in FORBIDDEN.items() if _covers(owner, module)
            for target in sorted(targets) if any(_covers(b, target) for b in banned)]


def test_every_module_has_a_layer():
    problems = unclassified(module_files())
    assert not problems, problems[0]


def test_no_import_goes_up_a_layer():
    graph = import_graph()
    assert len(graph) > 50 and graph["sb3_worldvln.policy"] >= {"sb3_worldvln.features"}
    problems = upward_imports(graph)
    assert not problems, "upward imports:\n" + "\n".join(problems)


def test_the_model_is_plain_torch_and_the_envs_know_no_model():
    problems = forbidden_imports(import_graph())
    assert not problems, "forbidden imports:\n" + "\n".join(problems)


def test_the_checker_sees_relative_and_function_level_imports(tmp_path):
    path = tmp_path / "x.py"
    path.write_text("from . import loss\nfrom .buffer import Rollout\n\n\ndef f():\n"
                    "    from ..policy import WorldVLNPolicy\n    import torch.nn\n")
    assert imports_of("sb3_worldvln.grpo.x", path, {"sb3_worldvln.grpo.loss"}) == {
        "sb3_worldvln.grpo.loss", "sb3_worldvln.grpo.buffer", "sb3_worldvln.policy", "torch.nn"}


def test_the_checker_reports_upward_sideways_forbidden_and_unclassified():
    fake = {
        "sb3_worldvln.model.config": {"sb3_worldvln.policy", "gymnasium.spaces", "sb3_worldvln.io"},
        "sb3_worldvln.envs.core": {"sb3_worldvln.model.config"},
        "sb3_worldvln.commands.sft": {"sb3_worldvln.sft", "sb3_worldvln.commands.eval", "sb3_worldvln"},
    }
    assert upward_imports(fake) == [
        "sb3_worldvln.envs.core (envs) imports sb3_worldvln.model.config (model)",
        "sb3_worldvln.model.config (model) imports sb3_worldvln.policy (policy)",
    ]
    assert forbidden_imports(fake) == ["sb3_worldvln.envs.core imports sb3_worldvln.model.config",
                                       "sb3_worldvln.model.config imports gymnasium.spaces"]
    assert unclassified(["sb3_worldvln.policy", "sb3_worldvln.helpers"]) == [
        "sb3_worldvln.helpers is in no layer: add its package prefix to one of LAYERS (commands, experiments, "
        "training, policy, model, envs, base) in tests/test_architecture.py"]
