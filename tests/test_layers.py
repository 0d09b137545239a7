"""The package's structure (docs/ARCHITECTURE.md): imports point one way with no cycles, every
file writer goes through fileio, and only runtime.py touches the process environment.
Static checks on the source (ast), no imports of the package."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "cfgdp_jax"
# lower number = lower layer; a module may import its own layer's and lower layers' modules
LAYER = {"sim": 1, "tasks": 1, "data": 2, "nn": 3, "diffusion": 3, "optim": 3, "policies": 4, "training": 5,
         "evaluation": 5, "serving": 6, "benchmarks": 6, "client": 6, "cli": 7}
BASE = {"config", "fileio", "checkpoint", "plotting", "runtime", "progress", "tracking", "distributed"}  # below every layer
# evaluation/paper/ runs the whole experiment (it trains the runs it evaluates)
SIDEWAYS_OK = {(f"cfgdp_jax.evaluation.paper.{m}", "cfgdp_jax.training.train") for m in ("estimate", "run")}


def _modules() -> dict[str, Path]:
    out = {}
    for f in PKG.rglob("*.py"):
        parts = f.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def _graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    def resolve(name: str) -> str:
        while name not in mods and "." in name:
            name = name.rsplit(".", 1)[0]
        return name

    g: dict[str, set[str]] = {m: set() for m in mods}
    for m, f in mods.items():
        for n in ast.walk(ast.parse(f.read_text())):
            names = []
            if isinstance(n, ast.Import):
                names = [a.name for a in n.names]
            elif isinstance(n, ast.ImportFrom) and n.module:
                names = [f"{n.module}.{a.name}" if f"{n.module}.{a.name}" in mods else n.module for a in n.names]
            elif isinstance(n, ast.Call) and getattr(n.func, "attr", "") == "import_module" and n.args \
                    and isinstance(n.args[0], ast.Constant):
                names = [str(n.args[0].value)]
            g[m] |= {resolve(x) for x in names if x.startswith("cfgdp_jax.")} - {m}
    return g


def _layer(module: str) -> int:
    top = module.split(".")[1]
    return 0 if top in BASE else LAYER[top]


def test_no_import_cycles():
    g = _graph(_modules())
    seen: dict[str, int] = {}  # 1 on the stack, 2 done
    cycles = []

    def visit(m, path):
        seen[m] = 1
        for d in sorted(g[m]):
            if seen.get(d) == 1:
                cycles.append(path[path.index(d):] + [d])
            elif d not in seen:
                visit(d, path + [d])
        seen[m] = 2

    for m in sorted(g):
        if m not in seen:
            visit(m, [m])
    assert not cycles, cycles


def test_imports_point_down():
    g = _graph(_modules())
    bad = [f"{m} -> {d}" for m, deps in g.items() if m != "cfgdp_jax" for d in deps
           if d != "cfgdp_jax" and (_layer(d) > _layer(m) or (
               _layer(d) == _layer(m) == 5 and m.split(".")[1] != d.split(".")[1]
               and (m, d) not in SIDEWAYS_OK))]
    assert not bad, bad
    # the command line lives in cli.py alone: no library module parses arguments or defines a
    # command (serving/loop.py, a measuring script run with `python -m`, keeps its own main)
    cli_code = []
    for name, f in _modules().items():
        if name in ("cfgdp_jax.cli", "cfgdp_jax.serving.loop"):
            continue
        for n in ast.walk(ast.parse(f.read_text())):
            if isinstance(n, ast.Import) and any(a.name == "argparse" for a in n.names):
                cli_code.append(f"{name}: imports argparse")
            if isinstance(n, ast.FunctionDef) and n.name == "add_arguments":
                cli_code.append(f"{name}: add_arguments")
    assert not cli_code, cli_code


def test_one_atomic_writer_and_one_environment_setup():
    writers, env = [], []
    for name, f in _modules().items():
        src = f.read_text()
        tree = ast.parse(src)
        for n in ast.walk(tree):
            if isinstance(n, ast.Attribute) and n.attr in ("replace", "mkstemp", "rename") \
                    and isinstance(n.value, ast.Name) and n.value.id in ("os", "tempfile"):
                writers.append(f"{name}:{n.lineno}")
            if isinstance(n, ast.Constant) and n.value in ("XLA_FLAGS", "MUJOCO_GL"):
                env.append(f"{name}:{n.lineno}")
    assert {w.split(":")[0] for w in writers} <= {"cfgdp_jax.fileio"}, writers
    assert {e.split(":")[0] for e in env} <= {"cfgdp_jax.runtime"}, env
