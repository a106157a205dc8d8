"""The package's layering: the folders follow the data flow, and no module imports from a later layer."""

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "dreamnav_jax"
# earlier layers first; a module may import its own layer and the ones before it
LAYERS = (("errors", "fileio", "batches", "compiles"), ("pairuav",), ("synth",), ("data",), ("models",),
          ("config", "sharding", "optim", "checkpoints", "run_log", "training"),
          ("coarse",), ("refine",), ("servo", "servo_report", "report", "predictor"), ("demo_rows", "demo", "commands", "cli", "__main__", "__init__"))


def layer_of(module: str) -> int:
    top = module.split(".")[1] if module.startswith("dreamnav_jax.") else "__init__"
    layer = next((i for i, names in enumerate(LAYERS) if top in names), None)
    assert layer is not None, f"{module} is in no layer of LAYERS: add it where it belongs"
    return layer


def test_no_module_imports_from_a_later_layer():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = "dreamnav_jax." + ".".join(path.relative_to(PACKAGE).with_suffix("").parts)
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("dreamnav_jax"):
                targets = [node.module] if node.module != "dreamnav_jax" else [f"dreamnav_jax.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.startswith("dreamnav_jax.")]
            upward += [f"{module} imports {t}" for t in targets if layer_of(t) > layer_of(module)]
    assert not upward, upward


def test_public_modules_import_from_the_package_and_the_cli_stays_light():
    from dreamnav_jax import geometry, metrics, predictions, submit

    assert geometry.pair_label(1, 2)[1] == -2.0 and callable(metrics.summarize)
    assert callable(predictions.align) and callable(submit.write_submission)
    code = "import sys, dreamnav_jax.cli; sys.exit('jax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0  # `dreamnav --help` does not load JAX


# where the renderer's field of view may be read: its definition, and the synthetic world that renders with it. Every
# other module takes the cameras' field of view as an argument, fitted on training pairs (`coarse.fov`)
RENDERER_CAMERA_READERS = ("pairuav/geometry.py", "synth/")


def renderer_camera_reads(package: Path) -> list[str]:
    """'<file>:<line>' of every name or attribute `HFOV_DEG` outside `RENDERER_CAMERA_READERS`."""
    reads = []
    for path in sorted(package.rglob("*.py")):
        relative = path.relative_to(package).as_posix()
        if relative.startswith(RENDERER_CAMERA_READERS):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            name = node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else None
            alias = isinstance(node, ast.alias) and node.name == "HFOV_DEG"
            if name == "HFOV_DEG" or alias:
                reads.append(f"{relative}:{getattr(node, 'lineno', '?')}")
    return reads


def test_no_run_time_path_reads_the_renderers_field_of_view(tmp_path):
    assert renderer_camera_reads(PACKAGE) == []
    # the check itself finds a read: a default argument, an import under another name, an attribute
    (tmp_path / "refine").mkdir()
    (tmp_path / "refine" / "a.py").write_text("from dreamnav_jax.pairuav import geometry\n"
                                              "def f(h=geometry.HFOV_DEG):\n    return h\n")
    (tmp_path / "b.py").write_text("from dreamnav_jax.pairuav.geometry import HFOV_DEG as H\n")
    (tmp_path / "synth").mkdir()
    (tmp_path / "synth" / "c.py").write_text("from dreamnav_jax.pairuav.geometry import HFOV_DEG\n")
    assert renderer_camera_reads(tmp_path) == ["b.py:1", "refine/a.py:2"]


def private_cross_imports(folders) -> list[str]:
    """'<file>:<line> <name>' where a module of the project uses another module's private name: `from m import _x`,
    or `m._x` with `m` a project module it imported (tests may; the package, tools and benchmarks may not)."""
    found = []
    for folder in folders:
        for path in sorted(folder.rglob("*.py")):
            tree = ast.parse(path.read_text())
            modules = set()  # local names bound to project modules
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("dreamnav_jax"):
                    for alias in node.names:
                        if alias.name.startswith("_") and not alias.name.startswith("__"):
                            found.append(f"{path.name}:{node.lineno} {node.module}.{alias.name}")
                        modules.add(alias.asname or alias.name)  # maybe a module (from pkg import module)
                elif isinstance(node, ast.Import):
                    modules.update(a.asname or a.name.split(".")[0] for a in node.names if a.name.startswith("dreamnav_jax"))
            for node in ast.walk(tree):
                if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                        and node.attr.startswith("_") and not node.attr.startswith("__")):
                    found.append(f"{path.name}:{node.lineno} {node.value.id}.{node.attr}")
    return found


def test_no_module_uses_another_modules_private_names():
    root = PACKAGE.parent
    assert not private_cross_imports([PACKAGE, root / "tools", root / "benchmarks"])
