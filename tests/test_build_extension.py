"""Packaging end to end: scripts/build_extension.py builds the linux-x64 zips of both flavours, each zip holds
the extension and only its own Python's and platform's wheels, Blender's tool validates them, and the py311
zip installs into an isolated Blender user folder and enables in a fresh bpy process that takes scipy,
robust_laplacian and potpourri3d from the bundled wheels, never from the venv.

Wheels are downloaded once into the build script's cache ($ROIFMAP_WHEEL_CACHE or ~/.cache/roifmap-wheels).
"""

import importlib.metadata
import importlib.util
import itertools
import json
import os
import re
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name, parse_wheel_filename
from packaging.version import Version

pytestmark = [pytest.mark.bpy, pytest.mark.slow]

REPO_ROOT = Path(__file__).resolve().parents[1]
SCRIPT = REPO_ROOT / "scripts" / "build_extension.py"
SOURCE_MANIFEST = tomllib.loads((REPO_ROOT / "blender_manifest.toml").read_text())
PLATFORM = "linux-x64"
# flavour -> (CPython tag, blender_version_min, blender_version_max or None)
FLAVOURS = {"py311": ("cp311", "4.2.0", "5.1.0"), "py313": ("cp313", "5.1.0", None)}
ZIP_NAME = f"{SOURCE_MANIFEST['id']}-{SOURCE_MANIFEST['version']}-{PLATFORM.replace('-', '_')}.zip"
EXTENSION_MODULE = f"bl_ext.user_default.{SOURCE_MANIFEST['id']}"
OPERATOR_IDNAME = re.compile(r"""bl_idname\s*=\s*["']roifmap\.(\w+)["']""")


def _bundled_pins() -> dict[str, Version]:
    pins = {}
    for line in (REPO_ROOT / "requirements" / "wheels.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            req = Requirement(line)
            (spec,) = req.specifier
            assert spec.operator == "==", f"requirements/wheels.txt: {line!r} is not an exact pin"
            pins[canonicalize_name(req.name)] = Version(spec.version)
    return pins


PINS = _bundled_pins()


def _blender_ext() -> Path:
    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        pytest.skip("bpy not installed: Blender's extension tool is not available")
    found = sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    assert found, "the bpy install has no bl_pkg/cli/blender_ext.py"
    return found[-1]


@pytest.fixture(scope="module")
def zips(tmp_path_factory) -> dict[str, Path]:
    _blender_ext()
    out = tmp_path_factory.mktemp("dist")
    cmd = [sys.executable, str(SCRIPT), "--flavour", "all", "--platform", PLATFORM, "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    built = {flavour: sorted(p.name for p in (out / flavour).glob("*.zip")) for flavour in FLAVOURS}
    assert built == {flavour: [ZIP_NAME] for flavour in FLAVOURS}, built
    return {flavour: out / flavour / ZIP_NAME for flavour in FLAVOURS}


def _zip_manifest(path: Path) -> dict:
    with zipfile.ZipFile(path) as archive:
        return tomllib.loads(archive.read("blender_manifest.toml").decode("utf-8"))


def _is_linux_x64(platform_tag: str) -> bool:
    return re.fullmatch(r"(manylinux\d*|manylinux_\d+_\d+|musllinux_\d+_\d+|linux)_x86_64", platform_tag) is not None


def test_bundled_pins_exclude_numpy_and_cover_the_core_runtime():
    assert "numpy" not in PINS, "Blender bundles numpy; the extension must not ship it"
    assert {"scipy", "robust-laplacian", "potpourri3d"} <= set(PINS)


def test_zips_hold_the_extension_files_and_nothing_from_development(zips):
    repo_core = {p.relative_to(REPO_ROOT).as_posix() for p in (REPO_ROOT / "core").glob("*.py")}
    for flavour, path in zips.items():
        names = zipfile.ZipFile(path).namelist()
        tops = {name.split("/")[0] for name in names}
        allowed = {"blender_manifest.toml", "__init__.py", "core", "roifmap_addon", "wheels"}
        extra = {top for top in tops - allowed if not top.startswith(("LICENSE", "COPYING"))}
        assert not extra, f"{flavour}: unexpected entries in the zip: {sorted(extra)}"
        assert {"blender_manifest.toml", "__init__.py", "roifmap_addon/__init__.py"} <= set(names)
        assert {n for n in names if n.startswith("core/") and n.count("/") == 1 and n.endswith(".py")} == repo_core
        junk = [n for n in names if "__pycache__" in n or n.endswith(".pyc") or "/." in n or n.startswith(".")]
        assert not junk, f"{flavour}: {junk}"


@pytest.mark.parametrize("flavour", sorted(FLAVOURS))
def test_zip_manifest_has_the_flavour_range_and_only_its_own_wheels(zips, flavour):
    python_tag, version_min, version_max = FLAVOURS[flavour]
    manifest = _zip_manifest(zips[flavour])
    for key in ("schema_version", "id", "version", "type", "license"):
        assert manifest[key] == SOURCE_MANIFEST[key], key
    assert manifest["blender_version_min"] == version_min
    assert manifest.get("blender_version_max") == version_max
    assert manifest["permissions"] == SOURCE_MANIFEST["permissions"]

    generated = manifest["build"]["generated"]
    assert generated["platforms"] == [PLATFORM]
    # Blender takes the platform's wheels from [build.generated]; the top-level list is the flavour's.
    with zipfile.ZipFile(zips[flavour]) as archive:
        packed = sorted(n for n in archive.namelist() if n.startswith("wheels/"))
    assert sorted(w.removeprefix("./") for w in generated["wheels"]) == packed

    for wheel in manifest["wheels"]:
        _, _, _, tags = parse_wheel_filename(wheel.rsplit("/", 1)[-1])
        assert {t.interpreter for t in tags} == {python_tag}, f"{flavour} lists a wheel for another Python: {wheel}"
    bundled = {}
    for wheel in generated["wheels"]:
        name, version, _, tags = parse_wheel_filename(wheel.rsplit("/", 1)[-1])
        assert all(_is_linux_x64(t.platform) for t in tags), f"{flavour} {PLATFORM} zip holds {wheel}"
        assert name not in bundled, f"two {name} wheels in the {flavour} {PLATFORM} zip"
        bundled[name] = version
    assert bundled == PINS


@pytest.mark.parametrize("flavour", sorted(FLAVOURS))
def test_blender_validates_each_zip(zips, flavour):
    proc = subprocess.run(
        [sys.executable, str(_blender_ext()), "validate", str(zips[flavour])], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Success" in proc.stdout


INSTALL = """
import json, os, sys
import bpy, addon_utils
zip_py311, zip_py313, name = sys.argv[1:4]
installed_dir = os.path.join(bpy.utils.user_resource("EXTENSIONS"), "user_default", name.rsplit(".", 1)[-1])
# Blender 5.0 must refuse the py313 zip (blender_version_min 5.1.0): it reports an error, installs nothing.
try:
    bpy.ops.extensions.package_install_files(filepath=zip_py313, repo="user_default", enable_on_install=True)
except RuntimeError:
    pass
py313_installed = os.path.isdir(installed_dir) or any(addon_utils.check(name))
result = bpy.ops.extensions.package_install_files(filepath=zip_py311, repo="user_default", enable_on_install=True)
print(json.dumps({"py313_installed": py313_installed, "result": sorted(result), "check": addon_utils.check(name),
                  "installed_dir": installed_dir, "extensions": bpy.utils.user_resource("EXTENSIONS")}))
"""

# Runs in a fresh process: the bundled site-packages precedes the venv's only if it existed at startup.
ENABLE = """
import json, sys
import bpy, addon_utils
name = sys.argv[1]
baseline = set(sys.modules)
errors = []
module = addon_utils.enable(name, default_set=True, handle_error=lambda ex: errors.append(repr(ex)))
enabled_check = addon_utils.check(name)
operators = sorted(dir(bpy.ops.roifmap))

import importlib
import numpy as np
import potpourri3d
import robust_laplacian
import scipy

# A closed torus, irregular enough to avoid degenerate test geometry: the add-on's spectral path.
n_u, n_v = 16, 12
u, v = np.meshgrid(np.arange(n_u) * 2 * np.pi / n_u, np.arange(n_v) * 2 * np.pi / n_v, indexing="ij")
r = 0.35 + 0.05 * np.cos(3 * u)
vertices = np.stack([(1 + r * np.cos(v)) * np.cos(u), (1 + r * np.cos(v)) * np.sin(u), r * np.sin(v)], -1)
vertices = vertices.reshape(-1, 3)
i, j = np.meshgrid(np.arange(n_u), np.arange(n_v), indexing="ij")
a, b = i * n_v + j, ((i + 1) % n_u) * n_v + j
c, d = ((i + 1) % n_u) * n_v + (j + 1) % n_v, i * n_v + (j + 1) % n_v
faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
core = importlib.import_module(name + ".core")
spectrum = core.compute_spectrum(vertices, faces, 8, cache=False)
gram = spectrum.evecs.T @ (spectrum.mass[:, None] * spectrum.evecs)

new_modules = {m: getattr(sys.modules[m], "__file__", None) for m in set(sys.modules) - baseline}
addon_utils.disable(name, default_set=True)
print(json.dumps({
    "errors": errors, "module_file": getattr(module, "__file__", None), "check": enabled_check,
    "operators": operators, "operators_after_disable": sorted(dir(bpy.ops.roifmap)),
    "scipy": [scipy.__version__, scipy.__file__], "robust_laplacian": robust_laplacian.__file__,
    "potpourri3d": potpourri3d.__file__,
    "evals": spectrum.evals.tolist(), "gram_error": float(np.abs(gram - np.eye(len(gram))).max()),
    "new_modules": new_modules, "extensions": bpy.utils.user_resource("EXTENSIONS"),
}))
"""


def _run_bpy(code: str, env: dict, *args: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, cwd=env["HOME"], timeout=300
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _blender_provided_distributions() -> set[str]:
    """bpy and everything it depends on: what a real Blender ships next to the extension."""
    todo, seen = ["bpy"], set()
    while todo:
        name = canonicalize_name(todo.pop())
        if name in seen:
            continue
        seen.add(name)
        for spec in importlib.metadata.requires(name) or []:
            req = Requirement(spec)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    return seen


def _venv_modules_blender_lacks(new_modules: dict[str, str | None]) -> list[str]:
    """Modules loaded from this venv's site-packages that a real Blender would not have."""
    site = Path(sysconfig.get_paths()["purelib"]).resolve()
    provided = _blender_provided_distributions()
    owners = importlib.metadata.packages_distributions()
    offenders = []
    for module, file in new_modules.items():
        if file is None or not Path(file).resolve().is_relative_to(site):
            continue
        dists = {canonicalize_name(d) for d in owners.get(module.split(".")[0], [])}
        if not dists & provided:
            offenders.append(f"{module} ({file})")
    return sorted(offenders)


def test_py311_zip_enables_in_a_fresh_blender_with_the_bundled_wheels(zips, tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender"), "HOME": str(home)}
    installed = _run_bpy(INSTALL, env, str(zips["py311"]), str(zips["py313"]), EXTENSION_MODULE)
    assert not installed["py313_installed"], "Blender 5.0 accepted the py313 zip"
    assert installed["result"] == ["FINISHED"] and installed["check"] == [True, True], installed
    assert Path(installed["installed_dir"], "blender_manifest.toml").is_file()
    extensions = Path(installed["extensions"])
    assert extensions.is_relative_to(tmp_path), "BLENDER_USER_RESOURCES did not isolate the extensions folder"
    bundle = extensions / ".local" / "lib" / "python3.11" / "site-packages"
    for name, version in PINS.items():
        assert list(bundle.glob(f"{name.replace('-', '_')}-{version}.dist-info")), f"{name} {version} not unpacked"

    run = _run_bpy(ENABLE, env, EXTENSION_MODULE)
    assert run["errors"] == [] and run["check"] == [True, True], run["errors"]
    assert Path(run["module_file"]).is_relative_to(extensions / "user_default" / SOURCE_MANIFEST["id"])
    assert run["scipy"][0] == str(PINS["scipy"])
    for label, file in (("scipy", run["scipy"][1]), ("robust_laplacian", run["robust_laplacian"]),
                        ("potpourri3d", run["potpourri3d"])):
        assert Path(file).is_relative_to(bundle), f"{label} came from {file}, not from the bundled wheel"
    offenders = _venv_modules_blender_lacks(run["new_modules"])
    assert not offenders, f"the extension needs packages that are neither bundled nor in Blender: {offenders}"

    evals = run["evals"]
    assert abs(evals[0]) < 1e-6 and all(x <= y + 1e-9 for x, y in itertools.pairwise(evals))
    assert evals[1] > 1e-3
    assert run["gram_error"] < 1e-8

    with zipfile.ZipFile(zips["py311"]) as archive:
        sources = [archive.read(n).decode() for n in archive.namelist() if re.match(r"roifmap_addon/.*\.py$", n)]
    declared = {op for source in sources for op in OPERATOR_IDNAME.findall(source)}
    missing = declared - set(run["operators"])
    assert not missing, f"operators declared in roifmap_addon but not registered: {sorted(missing)}"
    assert run["operators_after_disable"] == [], "disabling the extension left operators registered"
