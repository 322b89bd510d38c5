"""Build the roifmap extension zips: one per Python flavour and platform, with the runtime wheels bundled.

    python scripts/build_extension.py [--flavour py311|py313|all] [--platform linux-x64|...|all]
                                      [--out dist] [--wheel-cache DIR] [--pins requirements/wheels.txt]

Flavours (Blender notes section 0): py311 for Blender 4.2-5.0 (cp311 wheels, blender_version_max 5.1.0,
exclusive) and py313 for Blender 5.1+ (cp313 wheels). cp311 and cp313 wheels never share a zip, because
Blender 4.2.0 ignores the Python tag of bundled wheels. For each flavour the script downloads the wheels
pinned in requirements/wheels.txt (never numpy: Blender bundles it) into a cache, so reruns need no
network; stages the extension files with a generated manifest; then runs Blender's own extension tool
(bl_pkg/cli/blender_ext.py from the installed bpy wheel, pure Python, found without importing bpy, or
$BLENDER_EXT) to validate the staging tree, build it with --split-platforms into <out>/<flavour>/ and
validate every zip, e.g. dist/py311/roifmap-0.1.0-linux_x64.zip. Run it with the dev venv's Python
(.venv/bin/python), which has pip, packaging and the bpy wheel.
"""

import argparse
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from dataclasses import dataclass
from email.parser import Parser
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name, parse_wheel_filename
from packaging.version import Version

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PINS = REPO_ROOT / "requirements" / "wheels.txt"
MANIFEST_NAME = "blender_manifest.toml"

# What goes into the extension: the manifest (replaced by the generated one), the lazy root package, the
# pure core and the Blender layer. Licence files are added when the repository has them.
EXTENSION_PATHS = ("__init__.py", "core", "roifmap_addon")
LICENSE_GLOBS = ("LICENSE*", "COPYING*")
STAGING_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", ".*")

# Packages Blender provides itself and that must never be bundled.
BLENDER_PROVIDED = {"numpy"}


@dataclass(frozen=True)
class Flavour:
    python: str  # "3.11"
    blender_min: str
    blender_max: str | None  # exclusive
    numpy: str  # a numpy release that these Blender versions bundle, checked against the wheels' ranges


FLAVOURS = {
    "py311": Flavour(python="3.11", blender_min="4.2.0", blender_max="5.1.0", numpy="1.26.4"),
    "py313": Flavour(python="3.13", blender_min="5.1.0", blender_max=None, numpy="2.3.0"),
}

# pip platform tags per Blender platform, in order of preference. pip matches --platform literally for
# manylinux, so every glibc level up to 2.28 (the floor of Blender 4.2+ Linux builds) is listed; for
# macOS it also accepts older deployment targets. scipy's arm64 wheels need macOS 12 (OpenBLAS build);
# asking for 12.0 keeps pip off the macOS 14 Accelerate build.
PIP_PLATFORMS = {
    "linux-x64": (*(f"manylinux_2_{minor}_x86_64" for minor in range(28, 16, -1)), "manylinux2014_x86_64"),
    "macos-arm64": ("macosx_12_0_arm64",),
    "macos-x64": ("macosx_11_0_x86_64",),
    "windows-x64": ("win_amd64",),
}

# Marker environments per Blender platform, for the Requires-Dist markers of the downloaded wheels.
_POSIX = {"os_name": "posix"}
MARKER_PLATFORMS = {
    "linux-x64": {**_POSIX, "sys_platform": "linux", "platform_system": "Linux", "platform_machine": "x86_64"},
    "macos-arm64": {**_POSIX, "sys_platform": "darwin", "platform_system": "Darwin", "platform_machine": "arm64"},
    "macos-x64": {**_POSIX, "sys_platform": "darwin", "platform_system": "Darwin", "platform_machine": "x86_64"},
    "windows-x64": {
        "os_name": "nt",
        "sys_platform": "win32",
        "platform_system": "Windows",
        "platform_machine": "AMD64",
    },
}


class BuildError(RuntimeError):
    """The extension could not be built; the message names the package, file or step that failed."""


def read_pins(path: Path) -> list[Requirement]:
    """The exact `name==version` pins of `path` (comments and blank lines skipped)."""
    pins = []
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        specs = list(req.specifier)
        if len(specs) != 1 or specs[0].operator != "==" or req.marker or req.extras:
            raise BuildError(f"{path.name}:{number}: {line!r} is not a plain exact pin 'name==version'")
        if canonicalize_name(req.name) in BLENDER_PROVIDED:
            raise BuildError(f"{path.name}:{number}: {req.name} is bundled by Blender and must not be shipped")
        pins.append(req)
    if not pins:
        raise BuildError(f"{path.name} pins no wheels")
    return pins


def pinned_version(req: Requirement) -> Version:
    return Version(next(iter(req.specifier)).version)


def default_wheel_cache() -> Path:
    """$ROIFMAP_WHEEL_CACHE, else $XDG_CACHE_HOME/roifmap-wheels, else ~/.cache/roifmap-wheels."""
    if "ROIFMAP_WHEEL_CACHE" in os.environ:
        return Path(os.environ["ROIFMAP_WHEEL_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "roifmap-wheels"


def find_blender_ext() -> Path:
    """Blender's extension CLI: $BLENDER_EXT, else the copy inside the installed bpy wheel (bpy is not imported)."""
    if "BLENDER_EXT" in os.environ:
        path = Path(os.environ["BLENDER_EXT"])
        if not path.is_file():
            raise BuildError(f"$BLENDER_EXT points to {path}, which is not a file")
        return path
    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        raise BuildError(
            f"bpy is not installed for {sys.executable}: install requirements/blender.txt or set $BLENDER_EXT "
            "to the bl_pkg/cli/blender_ext.py of a Blender install"
        )
    found = sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise BuildError(f"no scripts/addons_core/bl_pkg/cli/blender_ext.py inside {Path(spec.origin).parent}")
    return found[-1]


def _cached_wheel(directory: Path, req: Requirement) -> Path | None:
    for path in sorted(directory.glob("*.whl")):
        name, version, _, _ = parse_wheel_filename(path.name)
        if name == canonicalize_name(req.name) and version == pinned_version(req):
            return path
    return None


def fetch_wheels(pins: list[Requirement], flavour: str, platform: str, cache: Path) -> list[Path]:
    """One wheel per pin for `flavour` on `platform`, from `cache`/<flavour>-<platform>/, downloading what is missing.

    Each cache folder only ever receives pip downloads for its own Python and platform, so any wheel of the
    pinned name and version found there fits.
    """
    directory = cache / f"{flavour}-{platform}"
    missing = [req for req in pins if _cached_wheel(directory, req) is None]
    if missing:
        directory.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check", "--quiet", "--no-deps"]
        cmd += ["--only-binary=:all:", "--implementation", "cp", "--python-version", FLAVOURS[flavour].python]
        for tag in PIP_PLATFORMS[platform]:
            cmd += ["--platform", tag]
        cmd += ["--dest", str(directory), *map(str, missing)]
        print(f"downloading {', '.join(map(str, missing))} for {flavour} {platform}", flush=True)
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(
                f"pip download failed for {flavour} {platform} ({', '.join(map(str, missing))}):\n{proc.stderr.strip()}"
            )
    wheels = []
    for req in pins:
        path = _cached_wheel(directory, req)
        if path is None:
            raise BuildError(f"pip reported success but no {req} wheel for {flavour} {platform} is in {directory}")
        wheels.append(path)
    return wheels


def wheel_requirements(wheel: Path) -> list[Requirement]:
    """The Requires-Dist entries of a wheel's METADATA."""
    with zipfile.ZipFile(wheel) as archive:
        metadata = [n for n in archive.namelist() if n.count("/") == 1 and n.endswith(".dist-info/METADATA")]
        if len(metadata) != 1:
            raise BuildError(f"{wheel.name}: expected one .dist-info/METADATA, found {metadata}")
        message = Parser().parsestr(archive.read(metadata[0]).decode("utf-8"))
    return [Requirement(value) for value in message.get_all("Requires-Dist") or []]


def check_dependencies(wheels: list[Path], pins: list[Requirement], flavour: str, platform: str) -> None:
    """Fail unless every runtime dependency of the wheels is pinned (at a matching version) or Blender's numpy."""
    python = FLAVOURS[flavour].python
    environment = {
        **MARKER_PLATFORMS[platform],
        "python_version": python,
        "python_full_version": f"{python}.0",
        "implementation_name": "cpython",
        "platform_python_implementation": "CPython",
        "extra": "",
    }
    provided = {canonicalize_name(req.name): pinned_version(req) for req in pins}
    provided.update({name: Version(FLAVOURS[flavour].numpy) for name in BLENDER_PROVIDED})
    for wheel in wheels:
        for dep in wheel_requirements(wheel):
            if dep.marker is not None and not dep.marker.evaluate(environment):
                continue
            name = canonicalize_name(dep.name)
            if name not in provided:
                raise BuildError(f"{wheel.name} needs {dep} for {flavour} {platform}: pin it so it is bundled")
            if not dep.specifier.contains(provided[name], prereleases=True):
                source = "Blender's" if name in BLENDER_PROVIDED else "the pinned"
                raise BuildError(f"{wheel.name} needs {dep}, but {source} {name} is {provided[name]} for {flavour}")


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        # A JSON string literal is a valid TOML basic string (same escapes, \uXXXX included).
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    raise BuildError(f"cannot write {type(value).__name__} value {value!r} into the manifest")


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key, ensure_ascii=False)


def to_toml(table: dict, prefix: str = "") -> str:
    """TOML text for a manifest dict of strings, ints, bools, lists of those, and nested tables."""
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    for key, value in table.items():
        if isinstance(value, dict):
            header = prefix + _toml_key(key)
            lines += ["", f"[{header}]", to_toml(value, header + ".").strip("\n")]
    return "\n".join(lines) + "\n"


def flavour_manifest(source: dict, flavour: str, platforms: list[str], wheel_names: list[str]) -> dict:
    """The source manifest with the flavour's Blender range, the built platforms and the bundled wheels."""
    spec = FLAVOURS[flavour]
    manifest = {}
    for key, value in source.items():
        if key == "blender_version_min":
            manifest[key] = spec.blender_min
            if spec.blender_max is not None:
                manifest["blender_version_max"] = spec.blender_max
        elif key == "platforms":
            manifest[key] = list(platforms)
            manifest["wheels"] = [f"./wheels/{name}" for name in wheel_names]
        elif key not in ("blender_version_max", "wheels"):
            manifest[key] = value
    if "platforms" not in manifest:
        raise BuildError(f"{MANIFEST_NAME} declares no platforms, which --split-platforms needs")
    return manifest


def stage(staging: Path, manifest: dict, wheels: list[Path]) -> None:
    """Write the extension files, `wheels` under wheels/ and the generated manifest into the empty dir `staging`."""
    for name in EXTENSION_PATHS:
        source = REPO_ROOT / name
        if source.is_dir():
            shutil.copytree(source, staging / name, ignore=STAGING_IGNORE)
        elif source.is_file():
            shutil.copy2(source, staging / name)
        else:
            raise BuildError(f"extension file {source} is missing")
    for pattern in LICENSE_GLOBS:
        for source in REPO_ROOT.glob(pattern):
            if source.is_file():
                shutil.copy2(source, staging / source.name)
    (staging / "wheels").mkdir()
    for wheel in wheels:
        shutil.copy2(wheel, staging / "wheels" / wheel.name)
    text = to_toml(manifest)
    if tomllib.loads(text) != manifest:
        raise BuildError("the generated manifest does not read back as written")
    (staging / MANIFEST_NAME).write_text(
        "# Generated by scripts/build_extension.py from the repository's blender_manifest.toml.\n" + text
    )


def run_blender_ext(tool: Path, *args: str) -> str:
    """Run Blender's extension CLI with this Python; return its output, or raise with it on failure."""
    proc = subprocess.run([sys.executable, str(tool), *args], capture_output=True, text=True)
    output = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0 or "FATAL_ERROR" in output:
        raise BuildError(f"blender_ext.py {' '.join(args)} failed (exit {proc.returncode}):\n{output}")
    return output


def build_flavour(
    flavour: str, platforms: list[str], pins: list[Requirement], out: Path, cache: Path, tool: Path
) -> list[Path]:
    """Build and validate the per-platform zips of one flavour, bundling `pins`, into `out`/<flavour>/; return them."""
    wheels = []
    for platform in platforms:
        found = fetch_wheels(pins, flavour, platform, cache)
        check_dependencies(found, pins, flavour, platform)
        wheels += found
    source = tomllib.loads((REPO_ROOT / MANIFEST_NAME).read_text())
    manifest = flavour_manifest(source, flavour, platforms, sorted({w.name for w in wheels}))
    target = out / flavour
    target.mkdir(parents=True, exist_ok=True)
    prefix = f"{manifest['id']}-{manifest['version']}-"
    zips = [target / f"{prefix}{platform.replace('-', '_')}.zip" for platform in platforms]
    for path in zips:
        path.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".staging-{flavour}-", dir=out) as staging:
        stage(Path(staging), manifest, wheels)
        run_blender_ext(tool, "validate", staging)
        run_blender_ext(tool, "build", "--source-dir", staging, "--output-dir", str(target), "--split-platforms")
    for path in zips:
        if not path.is_file():
            raise BuildError(f"blender_ext.py build did not write {path}")
        run_blender_ext(tool, "validate", str(path))
    return zips


def zip_wheels(path: Path) -> list[str]:
    with zipfile.ZipFile(path) as archive:
        return sorted(Path(n).name for n in archive.namelist() if n.startswith("wheels/") and n.endswith(".whl"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--flavour", choices=[*FLAVOURS, "all"], default="all")
    parser.add_argument("--platform", choices=[*PIP_PLATFORMS, "all"], default="all")
    parser.add_argument("--pins", type=Path, default=DEFAULT_PINS, help="wheel pins (default: requirements/wheels.txt)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "dist", help="output folder (default: dist)")
    parser.add_argument(
        "--wheel-cache", type=Path, default=None, help=f"wheel cache (default: {default_wheel_cache()})"
    )
    args = parser.parse_args(argv)

    flavours = list(FLAVOURS) if args.flavour == "all" else [args.flavour]
    platforms = list(PIP_PLATFORMS) if args.platform == "all" else [args.platform]
    cache = args.wheel_cache or default_wheel_cache()
    out = args.out.resolve()
    try:
        pins = read_pins(args.pins)
        tool = find_blender_ext()
        built = {flavour: build_flavour(flavour, platforms, pins, out, cache, tool) for flavour in flavours}
    except BuildError as ex:
        print(f"build_extension.py: {ex}", file=sys.stderr)
        return 1

    print(f"\nvalidated with {tool}")
    for flavour, zips in built.items():
        spec = FLAVOURS[flavour]
        versions = f">= {spec.blender_min}" + (f", < {spec.blender_max}" if spec.blender_max else "")
        print(f"{flavour} (Python {spec.python}, Blender {versions}):")
        for path in zips:
            print(f"  {path}  {path.stat().st_size / 2**20:.1f} MiB")
            for wheel in zip_wheels(path):
                print(f"    {wheel}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
