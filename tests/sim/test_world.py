"""The pybullet world: the skin mesh goes in as a file that renders as the in-memory mesh did,
and a rig built per scan hands its memory back."""

import ctypes
import ctypes.util
import gc

import numpy as np
import pybullet as pb
import pytest

import sim.world as world
from sim.rig import SimRig


def _in_memory_skin(monkeypatch, phantom_mesh):
    """Make build_world hand pybullet the skin as `vertices=` (the route it had before)."""
    original = pb.createVisualShape
    skin_files = set()

    def create(shape, *args, fileName=None, **kw):
        if fileName in skin_files:
            vertices, faces = phantom_mesh
            return original(
                shape, *args, vertices=vertices.tolist(), indices=faces.reshape(-1).tolist(), **kw
            )
        if fileName is None:
            return original(shape, *args, **kw)
        return original(shape, *args, fileName=fileName, **kw)

    real_file = world.skin_mesh_file

    def mesh_file(vertices, faces):
        path = real_file(vertices, faces)
        skin_files.add(path)
        return path

    monkeypatch.setattr(world.pb, "createVisualShape", create)
    monkeypatch.setattr(world, "skin_mesh_file", mesh_file)


@pytest.mark.parametrize("placement,scale", [("A", 1.0), ("-0.08,0.27,8", 1.06)])
def test_skin_file_renders_the_same_pixels_as_the_in_memory_mesh(monkeypatch, placement, scale):
    with SimRig(placement, seed=3, scale=scale, ultrasound=False) as rig:
        by_file = rig.rgbd()
        mesh = rig.phantom.skin_mesh_phantom()
    with monkeypatch.context() as m:
        _in_memory_skin(m, mesh)
        with SimRig(placement, seed=3, scale=scale, ultrasound=False) as rig:
            in_memory = rig.rgbd()
    assert np.isfinite(by_file.depth_m).mean() > 0.5  # the skin is in view
    np.testing.assert_array_equal(by_file.rgb, in_memory.rgb)
    np.testing.assert_array_equal(by_file.depth_m, in_memory.depth_m)


def test_skin_mesh_file_is_named_by_content_and_written_once():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]])
    f = np.array([[0, 1, 2]])
    a = world.skin_mesh_file(v, f)
    assert world.skin_mesh_file(v.copy(), f.copy()) == a
    assert world.skin_mesh_file(v * 2.0, f) != a
    text = open(a).read().splitlines()
    # a zero vertex gets btVector3::safeNormalize's (1, 0, 0), as pybullet's in-memory path
    assert "vn 1.0 0.0 0.0" in text
    assert text[-1] == "f 1/1/1 2/1/2 3/1/3"


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


@pytest.mark.skipif(not ctypes.util.find_library("c"), reason="needs glibc's malloc_trim")
def test_building_and_closing_rigs_does_not_accumulate_memory():
    """The skin given as `vertices=` stayed in pybullet after disconnect: ~2 MB per rig, so
    ten rigs grew the process by ~20 MB. Through the mesh file they grow it by ~0."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"))

    def settle() -> float:
        gc.collect()
        libc.malloc_trim(0)
        return _rss_mb()

    for _ in range(2):  # the first builds load the URDF, textures and the mesh file
        SimRig("A", seed=0, ultrasound=False).close()
    before = settle()
    for k in range(10):
        SimRig("A", seed=k, ultrasound=False).close()
    assert settle() - before < 6.0
