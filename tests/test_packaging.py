"""Packaging checks: the Blender manifest, the lazy extension root, core's import hygiene, and the
agreement between the requirement files and pyproject.toml."""

import ast
import importlib.util
import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO_ROOT = Path(__file__).resolve().parents[1]
MANIFEST = tomllib.loads((REPO_ROOT / "blender_manifest.toml").read_text())
PYPROJECT = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())

PLATFORMS = {"linux-x64", "macos-arm64", "macos-x64", "windows-x64"}
MANIFEST_REQUIRED = (
    "schema_version",
    "id",
    "name",
    "tagline",
    "version",
    "type",
    "maintainer",
    "license",
    "blender_version_min",
)
# Blender's own limit for terse fields (tagline, permission reasons): TERSE_DESCRIPTION_MAX_LENGTH.
TERSE_MAX = 64
CORE_THIRD_PARTY = {"numpy", "scipy", "robust_laplacian", "potpourri3d"}
BLENDER_MODULES = {"bpy", "bmesh", "mathutils", "bpy_extras", "gpu", "addon_utils"}


def _assert_terse(field: str, value: str) -> None:
    assert isinstance(value, str) and value.strip() == value and value, f"{field}: empty or padded"
    assert len(value) <= TERSE_MAX, f"{field}: {len(value)} characters, Blender allows {TERSE_MAX}"
    assert value[-1].isalnum() or value[-1] in ")]}", f"{field}: must not end with punctuation"


def test_manifest_has_required_keys_and_values():
    missing = [key for key in MANIFEST_REQUIRED if key not in MANIFEST]
    assert not missing, f"blender_manifest.toml lacks {missing}"
    assert MANIFEST["schema_version"] == "1.0.0"
    assert MANIFEST["id"] == "roifmap"
    assert MANIFEST["type"] == "add-on"
    assert MANIFEST["blender_version_min"] == "4.2.0"
    assert MANIFEST["license"] == ["SPDX:GPL-3.0-or-later"]
    assert set(MANIFEST["platforms"]) == PLATFORMS
    assert len(MANIFEST["platforms"]) == len(PLATFORMS)
    assert MANIFEST["version"] == PYPROJECT["project"]["version"]
    assert len(MANIFEST["version"].split(".")) == 3


def test_manifest_terse_fields_pass_blender_rules():
    _assert_terse("tagline", MANIFEST["tagline"])
    permissions = MANIFEST["permissions"]
    assert isinstance(permissions, dict), "permissions must be a table of key -> reason"
    assert set(permissions) <= {"files", "network", "clipboard", "camera", "microphone"}
    assert "files" in permissions, "the on-disk eigenpair cache needs the files permission"
    for key, reason in permissions.items():
        _assert_terse(f"permissions.{key}", reason)


def test_manifest_build_excludes_dev_files_and_repeats_defaults():
    build = MANIFEST["build"]
    assert "paths" not in build, "[build] takes paths or paths_exclude_pattern, not both"
    assert "generated" not in build, "[build.generated] is reserved for split builds"
    patterns = set(build["paths_exclude_pattern"])
    wanted = {"__pycache__/", ".*", "/*.zip", "*.blend[1-9]", "/tests/", "/bench/", "/scripts/", "/dist/", "/out/"}
    # Listed wheels are always packed; excluding /wheels/ keeps unlisted ones out of every split zip.
    wanted |= {"/requirements/", "/.venv*/", "/pyproject.toml", "/wheels/"}
    missing = wanted - patterns
    assert not missing, f"paths_exclude_pattern lacks {sorted(missing)}"


def test_no_tests_package():
    # With tests/__init__.py pytest imports the repo root as a package (Blender notes, section 3).
    assert not (REPO_ROOT / "tests" / "__init__.py").exists()


def _run_in_fresh_python(code: str) -> dict:
    """Run `code` in a new interpreter with the root package importable; return its JSON output."""
    prelude = (
        "import importlib.util, json, sys\n"
        f"root = {str(REPO_ROOT)!r}\n"
        "spec = importlib.util.spec_from_file_location(\n"
        "    'roifmap_ext', root + '/__init__.py', submodule_search_locations=[root])\n"
        "ext = importlib.util.module_from_spec(spec)\n"
        "sys.modules['roifmap_ext'] = ext\n"
        "spec.loader.exec_module(ext)\n"
    )
    proc = subprocess.run([sys.executable, "-c", prelude + code], capture_output=True, text=True, cwd="/", timeout=60)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_root_package_imports_without_bpy_and_stays_lazy():
    out = _run_in_fresh_python(
        "print(json.dumps({'bpy': 'bpy' in sys.modules,\n"
        "                  'addon': 'roifmap_ext.roifmap_addon' in sys.modules,\n"
        "                  'register': callable(getattr(ext, 'register', None)),\n"
        "                  'unregister': callable(getattr(ext, 'unregister', None))}))\n"
    )
    assert out == {"bpy": False, "addon": False, "register": True, "unregister": True}


def test_root_register_loads_the_addon_layer_relatively():
    out = _run_in_fresh_python(
        "try:\n"
        "    ext.register()\n"
        "except ModuleNotFoundError as ex:\n"
        "    print(json.dumps({'missing': ex.name})); raise SystemExit(0)\n"
        "loaded = 'roifmap_ext.roifmap_addon' in sys.modules\n"
        "ext.unregister()\n"
        "print(json.dumps({'missing': None, 'loaded': loaded}))\n"
    )
    if out["missing"] == "bpy":
        pytest.skip("the Blender layer needs bpy to register")
    assert out == {"missing": None, "loaded": True}


def test_root_init_has_no_module_level_imports_of_blender_or_addon():
    tree = ast.parse((REPO_ROOT / "__init__.py").read_text())
    top_level_imports = [node for node in tree.body if isinstance(node, ast.Import | ast.ImportFrom)]
    assert not top_level_imports, "the root __init__ must import roifmap_addon (and bpy) lazily"


def _absolute_imports(path: Path) -> set[str]:
    """Top-level module names that `path` imports absolutely, anywhere in the file."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


OPTIONAL_IMPORTS = {"cli.py": {"trimesh", "distributed"}, "dask_runner.py": {"dask", "distributed"}}


def test_the_add_on_never_imports_dask():
    sources = [REPO_ROOT / "__init__.py", *sorted((REPO_ROOT / "roifmap_addon").rglob("*.py"))]
    offenders = [str(p.relative_to(REPO_ROOT)) for p in sources if _absolute_imports(p) & {"dask", "distributed"}]
    assert not offenders


def test_core_imports_only_stdlib_and_its_four_dependencies():
    sources = sorted((REPO_ROOT / "core").rglob("*.py"))
    assert sources, "core/ holds no Python files"
    allowed = set(sys.stdlib_module_names) | CORE_THIRD_PARTY
    offenders = {}
    for path in sources:
        # the command line's optional dependencies, imported only when it runs: the mesh reader, and Dask for
        # --dask (its runner module is imported by cli.py alone)
        optional = OPTIONAL_IMPORTS.get(path.name, set())
        bad = _absolute_imports(path) - allowed - optional
        if bad:
            offenders[str(path.relative_to(REPO_ROOT))] = sorted(bad)
    # `core` itself counts as an offender: core modules must import each other relatively.
    assert not offenders, f"core imports outside numpy/scipy/robust_laplacian/potpourri3d: {offenders}"


def test_extension_code_never_imports_pyfm():
    sources = [REPO_ROOT / "__init__.py", *sorted((REPO_ROOT / "roifmap_addon").rglob("*.py"))]
    offenders = [str(p.relative_to(REPO_ROOT)) for p in sources if "pyFM" in _absolute_imports(p)]
    assert not offenders, f"pyFM is a bench/test reference only, imported by {offenders}"


def _read_pins(name: str) -> dict[str, Requirement]:
    pins = {}
    for line in (REPO_ROOT / "requirements" / name).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            req = Requirement(line)
            assert len(req.specifier) == 1 and next(iter(req.specifier)).operator == "==", (
                f"requirements/{name}: {line!r} is not an exact pin"
            )
            pins[canonicalize_name(req.name)] = req
    return pins


def _pinned_version(req: Requirement) -> Version:
    return Version(next(iter(req.specifier)).version)


def _by_name(specs: list[str]) -> dict[str, Requirement]:
    return {canonicalize_name(req.name): req for req in map(Requirement, specs)}


@pytest.mark.parametrize("name", ["core.txt", "core-numpy2.txt"])
def test_core_requirements_satisfy_pyproject(name):
    declared = _by_name(PYPROJECT["project"]["dependencies"])
    pins = _read_pins(name)
    assert set(pins) == set(declared), f"requirements/{name} and pyproject name different packages"
    for key, req in declared.items():
        version = _pinned_version(pins[key])
        assert req.specifier.contains(version), f"requirements/{name}: {key}=={version} not in {req}"


def test_numpy_pins_cover_both_blender_numpy_lines():
    assert _pinned_version(_read_pins("core.txt")["numpy"]).release[:2] == (1, 26)
    assert _pinned_version(_read_pins("core-numpy2.txt")["numpy"]).major == 2
    core, numpy2 = _read_pins("core.txt"), _read_pins("core-numpy2.txt")
    assert {k: str(v) for k, v in core.items() if k != "numpy"} == {
        k: str(v) for k, v in numpy2.items() if k != "numpy"
    }


def test_the_tests_run_the_versions_the_zips_bundle():
    """What ships is what is tested: every wheel pinned for the zips (requirements/wheels.txt) is installed here at
    that version, and the dev pins name the same versions."""
    from importlib.metadata import version

    bundled = _read_pins("wheels.txt")
    for name in ("core.txt", "core-numpy2.txt"):
        pins = _read_pins(name)
        assert {k: str(pins[k]) for k in bundled} == {k: str(v) for k, v in bundled.items()}, f"requirements/{name}"
    installed = {key: Version(version(key)) for key in bundled}
    assert installed == {key: _pinned_version(req) for key, req in bundled.items()}


@pytest.mark.parametrize("extra", ["dev", "bench"])
def test_tool_requirements_match_pyproject_extras(extra):
    extras = PYPROJECT["project"]["optional-dependencies"][extra]
    declared = {k: str(v.specifier) for k, v in _by_name(extras).items()}
    pinned = {k: str(v.specifier) for k, v in _read_pins(f"{extra}.txt").items()}
    assert pinned == declared


def _blender_ext() -> Path:
    """Blender's extension CLI (pure Python, shipped in the bpy wheel), or skip."""
    if "BLENDER_EXT" in os.environ:
        return Path(os.environ["BLENDER_EXT"])
    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        pytest.skip("bpy not installed: Blender's extension validator is not available")
    found = sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        pytest.skip("blender_ext.py not found in the bpy install")
    return found[0]


@pytest.mark.bpy
def test_blender_validates_and_builds_the_source_tree(tmp_path):
    tool = _blender_ext()
    validate = subprocess.run([sys.executable, str(tool), "validate", str(REPO_ROOT)], capture_output=True, text=True)
    assert validate.returncode == 0, validate.stdout + validate.stderr
    build = subprocess.run(
        [
            sys.executable,
            str(tool),
            "build",
            "--source-dir",
            str(REPO_ROOT),
            "--output-dir",
            str(tmp_path),
            "--split-platforms",
        ],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stdout + build.stderr
    zips = sorted(p.name for p in tmp_path.glob("*.zip"))
    assert zips == sorted(f"roifmap-{MANIFEST['version']}-{p.replace('-', '_')}.zip" for p in PLATFORMS)
    names = zipfile.ZipFile(tmp_path / zips[0]).namelist()
    for required in ("blender_manifest.toml", "__init__.py", "roifmap_addon/__init__.py", "core/__init__.py"):
        assert required in names
    leaked = [
        n
        for n in names
        if n.split("/")[0] in {"tests", "bench", "scripts", "requirements", ".ci"}
        or n == "pyproject.toml"
        or n.startswith(".venv")
        or "__pycache__" in n
    ]
    assert not leaked, f"dev files in the extension zip: {leaked}"
