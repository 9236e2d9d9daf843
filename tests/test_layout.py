"""The project installs under one namespace: nothing it ships shadows Hugging Face `datasets` or lands at the top."""

import subprocess
import sys
import textwrap
from importlib.metadata import distribution
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_hugging_face_style_datasets_is_not_shadowed(tmp_path):
    # A stand-in `datasets` package on another path, as Hugging Face's would be in site-packages.
    fake = tmp_path / "datasets"
    fake.mkdir()
    (fake / "__init__.py").write_text("def load_dataset(*a, **k):\n    return 'hf'\n")
    code = textwrap.dedent("""
        import datasets, promptdrive.datasets, promptdrive.collector
        print(datasets.__file__)
        print(datasets.load_dataset())
        print(promptdrive.datasets.__file__)
    """)
    out = subprocess.run([sys.executable, "-P", "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}, check=True).stdout.split()
    assert out[0] == str(fake / "__init__.py")
    assert out[1] == "hf"
    assert Path(out[2]).resolve() == (ROOT / "datasets" / "__init__.py").resolve()


def test_only_promptdrive_is_a_top_level_name(tmp_path):
    # setuptools records the top-level import names a distribution installs.
    assert distribution("promptdrive").read_text("top_level.txt").split() == ["promptdrive"]
    # And from outside the checkout (no cwd on sys.path), none of the folder names is importable from it.
    code = textwrap.dedent("""
        import importlib.util
        for name in ("common", "collector", "descriptor", "datasets", "prompts", "trainer", "evaluator"):
            spec = importlib.util.find_spec(name)
            print(name, spec.origin if spec is not None else None)
    """)
    out = subprocess.run([sys.executable, "-P", "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    for line in out:
        name, origin = line.split(" ", 1)
        # Another package of that name (Hugging Face's datasets in a venv) is fine; our own folder is not.
        ours = (ROOT / name) in Path(origin).resolve().parents if origin != "None" else False
        assert not ours, f"`import {name}` gives {origin}"
    from promptdrive.collector import __version__

    assert __version__ == distribution("promptdrive").version


# docs/design.md section 2: which folder may import which (besides itself). `common` is below every stage and
# imports nothing of the project; no stage imports a later one.
IMPORT_TABLE = {
    "common": set(),
    "collector": {"common"},
    "datasets": {"common"},
    "prompts": set(),
    "descriptor": {"common", "collector", "datasets", "prompts"},
    "trainer": {"common", "collector", "datasets", "descriptor"},
    "evaluator": {"common", "collector", "datasets", "descriptor", "trainer", "prompts"},
}
NO_SIMULATOR_OR_TORCH = ("common", "descriptor", "datasets")


def test_every_import_follows_the_design_table():
    import ast

    problems = []
    for folder, allowed in IMPORT_TABLE.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
                for name in names:
                    parts = name.split(".")
                    if parts[0] == "promptdrive" and len(parts) > 1 and parts[1] != folder \
                            and parts[1] not in allowed:
                        problems.append(f"{path.relative_to(ROOT)} imports {name}")
                    if folder in NO_SIMULATOR_OR_TORCH and parts[0] in ("libsumo", "traci", "highway_env", "torch"):
                        problems.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not problems, problems


def test_common_imports_no_stage_and_no_heavy_library():
    # A stage that only hashes a string or claims a folder must not pay for the simulators, cv2 or torch.
    code = textwrap.dedent("""
        import sys
        import promptdrive.common.errors, promptdrive.common.outputs, promptdrive.common.engine
        import promptdrive.common.hashing, promptdrive.common.definitions, promptdrive.common.controller
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("libsumo", "traci", "highway_env", "torch", "cv2")
                        or (m.startswith("promptdrive.") and not m.startswith("promptdrive.common")))
        print(" ".join(loaded))
    """)
    out = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == [], out
