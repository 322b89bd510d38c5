"""bpy-layer test setup: the working tree loaded as a real extension through a symlinked temporary repository
(notes §7.3), an empty scene for every test, and generated meshes with ground truth.

BLENDER_USER_RESOURCES points to a temporary folder (unless set), so a developer's Blender config, extensions
and caches are never touched; it must be set before bpy is first imported, hence at module level here.
"""

from __future__ import annotations

import atexit
import importlib
import os
import shutil
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pytest
from addon_helpers import SMALL, add_mesh

REPO = Path(__file__).resolve().parents[2]

if "BLENDER_USER_RESOURCES" not in os.environ:
    _user = tempfile.mkdtemp(prefix="roifmap_bpy_user_")
    os.environ["BLENDER_USER_RESOURCES"] = _user
    atexit.register(shutil.rmtree, _user, True)


@pytest.fixture(scope="session")
def addon(tmp_path_factory):
    """The enabled extension module (bl_ext.pytest_repo.roifmap), loaded the way Blender loads it."""
    bpy = pytest.importorskip("bpy")
    import addon_utils

    pkg_id = tomllib.loads((REPO / "blender_manifest.toml").read_text())["id"]
    repo_dir = tmp_path_factory.mktemp("ext_repo")
    (repo_dir / pkg_id).symlink_to(REPO, target_is_directory=True)
    bpy.context.preferences.extensions.repos.new(
        name="pytest", module="pytest_repo", custom_directory=str(repo_dir), source="USER"
    )
    name = f"bl_ext.pytest_repo.{pkg_id}"
    errors = []
    module = addon_utils.enable(name, default_set=True, handle_error=errors.append)
    assert module is not None, errors
    yield module
    addon_utils.disable(name, default_set=True)


@pytest.fixture(scope="session")
def api(addon):
    """roifmap_addon.api of the loaded extension."""
    return importlib.import_module(f"{addon.__name__}.roifmap_addon.api")


@pytest.fixture
def bpy(addon):
    """bpy with an empty scene (read_homefile keeps the extension enabled; read_factory_settings would not)."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy


@pytest.fixture(scope="session")
def collection():
    """Three generated full shapes (reference + 2 posed, remeshed, moved and scaled instances) with truth."""
    from core.synthetic import make_collection

    return make_collection(3, 1000, seed=3)


@pytest.fixture(scope="session")
def roi_faces(collection):
    """(f,) face ids on the reference: the geodesic ball holding 12 % of the area around the left arm's tip."""
    from core.synthetic import ball_roi_faces

    ref = collection.shapes[0]
    return ball_roi_faces(ref.vertices, ref.faces, ref.landmarks["arm_l"], 0.12)


@pytest.fixture
def scene(bpy, collection, roi_faces):
    """The collection as objects "reference", "shape_1", "shape_2", the reference's ROI stored (Object Mode) and
    the scene set up with small parameters. Returns (reference, [targets])."""
    objs = [
        add_mesh(bpy, name, s.vertices, s.faces)
        for name, s in zip(["reference", "shape_1", "shape_2"], collection.shapes, strict=True)
    ]
    flags = np.zeros(len(collection.shapes[0].faces), dtype=np.int32)
    flags[roi_faces] = 1
    attr = objs[0].data.attributes.new("roifmap_roi_faces", "INT", "FACE")
    attr.data.foreach_set("value", flags)
    props = bpy.context.scene.roifmap
    props.reference = objs[0]
    for obj in objs[1:]:
        props.targets.add().object = obj
    for key, value in SMALL.items():
        setattr(props, key, value)
    return objs[0], objs[1:]
