"""The house rules that keep the code easy to read (issue 15): no import circle between
the project's modules (imports inside functions count too), and stage functions short
enough to read as orchestrators."""

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def module_imports() -> dict[str, set[str]]:
    """{module: the project modules it imports, anywhere in the file}, for engine/ and addon/."""
    files = {}
    for root in ("engine", "addon"):
        for path in (REPO / root).rglob("*.py"):
            name = ".".join(path.relative_to(REPO).with_suffix("").parts)
            files[name.removesuffix(".__init__")] = path
    graph = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)] if node.level else []
                module = ".".join(base + ([node.module] if node.module else []))
                for alias in node.names:
                    target = f"{module}.{alias.name}"
                    deps.add(target if target in files else module)
            elif isinstance(node, ast.Import):
                deps.update(alias.name for alias in node.names)
        graph[name] = {d for d in deps if d in files and d != name}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_circle_finder_finds_a_planted_circle():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_itself_through_others():
    graph = module_imports()
    assert {"engine.stages.outputs", "engine.core.camera", "addon.importer"} <= set(graph)
    assert circles(graph) == []


# Functions over 60 lines, at their length when the rule went tree-wide (issue 33). The list may only
# shrink (an entry may not grow, and one that is split goes); it is empty now: keep it so.
LONG_FUNCTIONS: dict[str, int] = {}


def function_lengths() -> dict[str, int]:
    """{"path:function": lines} of every function in engine/ and addon/."""
    lengths = {}
    for root in ("engine", "addon"):
        for path in sorted((REPO / root).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    key = f"{path.relative_to(REPO).as_posix()}:{node.name}"
                    lengths[key] = max(lengths.get(key, 0), node.end_lineno - node.lineno + 1)
    return lengths


def test_no_function_in_the_stages_is_over_sixty_lines():
    long = [k for k, n in function_lengths().items() if k.startswith("engine/stages/") and n > 60]
    assert long == []


def test_no_function_is_over_sixty_lines_but_the_shrinking_few():
    lengths = function_lengths()
    over = {k: n for k, n in lengths.items() if n > 60}
    assert {k: n for k, n in over.items() if k not in LONG_FUNCTIONS} == {}, "split these (60 lines at most)"
    assert {k: n for k, n in over.items() if n > LONG_FUNCTIONS.get(k, 60)} == {}, "these grew: split them"
    stale = [k for k in LONG_FUNCTIONS if lengths.get(k, 0) <= 60]
    assert stale == [], "these are 60 lines or fewer now (or gone): take them off LONG_FUNCTIONS"


# What differs between Windows and POSIX lives in engine/core/portable.py alone (issue 35).
OS_SPECIFIC_IMPORTS = {"fcntl", "msvcrt", "termios", "pwd", "grp", "winreg", "_winapi"}
OS_SPECIFIC_CALLS = {
    ("os", "killpg"),
    ("os", "setsid"),
    ("os", "setpgrp"),
    ("os", "getpgid"),
    ("os", "fork"),
    ("signal", "SIGKILL"),
    ("signal", "SIGBREAK"),
    ("signal", "CTRL_BREAK_EVENT"),
}


def os_specific_uses(path: Path) -> list[str]:
    """Every OS-specific import, call or constant in ``path`` (and any ``shell=True``)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name.split(".")[0] in OS_SPECIFIC_IMPORTS]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in OS_SPECIFIC_IMPORTS:
            found.append(node.module)
        elif isinstance(node, ast.ImportFrom) and node.module in ("os", "signal"):
            found += [f"{node.module}.{a.name}" for a in node.names if (node.module, a.name) in OS_SPECIFIC_CALLS]
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            if (node.value.id, node.attr) in OS_SPECIFIC_CALLS:
                found.append(f"{node.value.id}.{node.attr}")
        elif isinstance(node, ast.keyword) and node.arg == "shell":
            found.append("shell=")
        elif (
            isinstance(node, ast.Attribute)
            and node.attr in ("startfile", "system", "popen")
            and isinstance(node.value, ast.Name)
            and node.value.id == "os"
        ):
            found.append(f"os.{node.attr}")
    return [f"{path.name if not path.is_relative_to(REPO) else path.relative_to(REPO)}: {use}" for use in found]


def test_the_finder_of_os_specific_code_finds_each_kind(tmp_path):
    planted = tmp_path / "planted.py"
    planted.write_text(
        "import fcntl\nfrom msvcrt import locking\nimport os, signal, subprocess\n"
        "os.killpg(1, signal.SIGKILL)\nsubprocess.run('ls', shell=True)\n",
        encoding="utf-8",
    )
    assert os_specific_uses(planted) == [
        f"planted.py: {use}" for use in ("fcntl", "msvcrt", "os.killpg", "signal.SIGKILL", "shell=")
    ]


def test_only_the_portable_module_touches_the_operating_system():
    sources = [
        *(REPO / "engine").rglob("*.py"),
        *(REPO / "addon").rglob("*.py"),
        *(REPO / "tools").rglob("*.py"),
        REPO / "__init__.py",
    ]
    portable = REPO / "engine" / "core" / "portable.py"
    uses = [use for path in sources if path != portable for use in os_specific_uses(path)]
    assert uses == []


# The light core (issue 33): what Blender's Python loads of the engine is engine/core/ alone, and the
# core needs the standard library and numpy alone.
def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, absolute name) of every import in ``path``, inside functions too (``from a import b``
    gives ``a.b``); relative imports are resolved against the file's package."""
    name = ".".join(path.relative_to(REPO).with_suffix("").parts)
    package = name.removesuffix(".__init__") if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            parts = package.split(".")
            base = ".".join(parts[: len(parts) - (node.level - 1)]) if node.level else ""
            module = ".".join(p for p in (base, node.module or "") if p)
            found += [(node.lineno, f"{module}.{a.name}" if module else a.name) for a in node.names]
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
    return found


def test_the_addon_imports_nothing_of_the_engine_but_its_core():
    outside = [
        f"{path.relative_to(REPO)}:{line}: {module}"
        for path in sorted((REPO / "addon").rglob("*.py"))
        for line, module in imports_of(path)
        if module.startswith("engine.") and not module.startswith("engine.core")
    ]
    assert outside == []


def test_the_core_needs_the_standard_library_and_numpy_alone():
    import sys

    allowed = set(sys.stdlib_module_names) | {"numpy"}
    foreign = [
        f"{path.relative_to(REPO)}:{line}: {module}"
        for path in sorted((REPO / "engine" / "core").rglob("*.py"))
        for line, module in imports_of(path)
        if not module.startswith("engine.core") and module.split(".")[0] not in allowed
    ]
    assert (REPO / "engine" / "core" / "camera.py").exists() and foreign == []


def test_the_import_finder_resolves_relative_imports():
    # the add-on is the engine's sibling package in the repository (and in the extension)
    process = [module for _, module in imports_of(REPO / "addon" / "process.py")]
    assert "engine.core.portable" in process and "subprocess" in process
    errors = [module for _, module in imports_of(REPO / "engine" / "errors.py")]
    assert errors == ["engine.core.protocol.ERROR_CODES"]


# Every stage has the one interface (engine/stages/stage.py), and reads only stages before it.
def test_every_stage_module_has_the_stage_interface_and_reads_only_earlier_stages():
    import inspect

    from engine.core import names
    from engine.records import StageOutcome
    from engine.stages import PIPELINE
    from engine.stages.stage import Stage

    assert tuple(stage.NAME for stage in PIPELINE) == names.STAGES
    for position, stage in enumerate(PIPELINE):
        assert isinstance(stage, Stage), stage.__name__
        assert isinstance(stage.VERSION, int) and stage.VERSION >= 1, stage.NAME
        assert set(stage.DEPENDS) <= set(names.STAGES[:position]), f"{stage.NAME} reads a later stage"
        assert list(inspect.signature(stage.inputs).parameters) == ["job", "cfg"], stage.NAME
        assert list(inspect.signature(stage.run).parameters) == ["job", "cfg", "progress"], stage.NAME
        assert inspect.signature(stage.run).return_annotation is StageOutcome, (
            f"{stage.NAME}.run returns a StageOutcome"
        )
    # and a module without the interface is not one
    assert not isinstance(inspect, Stage)


def test_a_stage_reads_the_files_of_the_stages_it_declares():
    # stages/outputs.py names the stage folder it opens (stage_folder(job, "x")); a stage module that calls
    # outputs.<reader> of a stage must list that stage in DEPENDS
    from engine.stages import PIPELINE

    readers = {
        "IngestOutputs": "ingest",
        "sfm_sets": "sfm",
        "sfm_summary": "sfm",
        "SfmSet": "sfm",
        "IpsaSet": "ipsa",
        "depth_set": "depth",
        "depth_maps": "depth",
        "field_sets": "field",
        "FieldSet": "field",
        "mesh_sets": "mesh",
        "MeshSet": "mesh",
        "TextureSet": "texture",
        "draft_sets": "drafts",
    }
    for stage in PIPELINE:
        source = Path(stage.__file__).read_text(encoding="utf-8")
        used = {stage_name for reader, stage_name in readers.items() if f"outputs.{reader}" in source}
        used |= set(re.findall(r'outputs\.stage_sets\([a-z_.]+, "([a-z]+)"\)', source))
        assert used - {stage.NAME} <= set(stage.DEPENDS), f"{stage.NAME} reads {used} but DEPENDS {stage.DEPENDS}"


# Libraries import what they need at the top (issue 33): an import inside a function is for the entry
# points alone (the stages, which the runner loads before it knows which will run, the command line and
# the benchmark commands), an environment check (inside try: ... except ImportError) or the one
# operating-system module of two (engine/core/portable.py).
ENTRY_POINTS = ("engine/stages/", "engine/bench/", "engine/cli.py", "engine/__main__.py")
OS_MODULES = {"fcntl", "msvcrt"}


def imports_inside_functions(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    guarded = {id(node) for t in ast.walk(tree) if isinstance(t, ast.Try) for stmt in t.body for node in ast.walk(stmt)}
    found = []
    for function in ast.walk(tree):
        if isinstance(function, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(function):
                if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in guarded:
                    modules = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or "."]
                    if not {m.split(".")[0] for m in modules} <= OS_MODULES:
                        found.append(f"{path.name}:{node.lineno}: {', '.join(modules)}")
    return sorted(set(found))


def test_the_finder_of_imports_inside_functions_finds_them(tmp_path):
    planted = tmp_path / "planted.py"
    planted.write_text(
        "import os\n\ndef f():\n    import cv2\n    try:\n        import torch\n"
        "    except ImportError:\n        pass\n    import fcntl\n    from ..x import y\n",
        encoding="utf-8",
    )
    assert imports_inside_functions(planted) == ["planted.py:10: x", "planted.py:4: cv2"]


def test_libraries_import_at_the_top():
    lazy = [
        f"{path.relative_to(REPO).parent}/{use}"
        for path in sorted((REPO / "engine").rglob("*.py"))
        if not path.relative_to(REPO).as_posix().startswith(ENTRY_POINTS)
        for use in imports_inside_functions(path)
    ]
    assert lazy == []


# A library takes its own small settings (engine/extract/build.py's SurfaceSettings, engine/field/settings.py's
# TrainSettings), made by its stage: it never imports the job's configuration (issue 33).
JOB_LAYER = ("engine/config.py", "engine/job.py", "engine/runner.py", "engine/corrections.py")


def test_no_library_imports_the_jobs_configuration():
    importers = [
        f"{path.relative_to(REPO)}:{line}"
        for path in sorted((REPO / "engine").rglob("*.py"))
        if not path.relative_to(REPO).as_posix().startswith(ENTRY_POINTS + JOB_LAYER)
        for line, module in imports_of(path)
        if module == "engine.config" or module.startswith("engine.config.")
    ]
    assert importers == []
