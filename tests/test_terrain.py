"""Terrain from files: meshes through trimesh, heightfields from PNG and .npy grids, and the
one-line errors for files that cannot be used."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

import sim
from pipeline import scenes, terrain
from pipeline.commands import app

SCENE = """
name = "terrain"
duration = 0.8
dt = 0.004
max_particles = 2000
[bounds]
min = [-3, -3, -1]
max = [3, 3, 4]
[[emitters]]
kind = "nozzle"
position = [0, 0, 2]
direction = [0, 0, -1]
speed = 2.0
rate = 2000
spread_deg = 5
[[solids]]
{solid}
"""


def write_scene(folder, solid: str):
    path = folder / "scene.toml"
    path.write_text(SCENE.format(solid=solid))
    return path


def ground(size: float = 2.0) -> trimesh.Trimesh:
    """A square ground at z = 0, 2 triangles."""
    half = size / 2
    vertices = [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]]
    return trimesh.Trimesh(vertices=vertices, faces=[[0, 1, 2], [0, 2, 3]], process=False)


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".ply", ".glb", ".off"])
def test_a_mesh_file_becomes_the_solid_it_describes(tmp_path, suffix):
    """Every usual format gives the same triangles (STL repeats shared vertices, so compare
    the triangles' corners, not the vertex lists)."""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    mesh.export(tmp_path / f"rock{suffix}")
    spec = scenes.load(write_scene(tmp_path, f'kind = "mesh"\nfile = "rock{suffix}"'))
    solid = spec.scene.solids[0]
    corners = np.array(solid.vertices)[np.array(solid.triangles)]
    expected = mesh.vertices[mesh.faces]
    assert corners.shape == expected.shape == (320, 3, 3)
    # The same set of triangles: sort corner rows so the comparison ignores vertex order.
    key = lambda c: np.sort(np.round(c.reshape(len(c), -1), 6), axis=0)  # noqa: E731
    assert np.allclose(key(corners), key(expected), atol=1e-6)
    assert solid.file == f"rock{suffix}"
    assert len(spec.assets) == 1 and spec.assets[0][0] == f"rock{suffix}"


def test_the_mesh_transform_scales_turns_and_moves_it(tmp_path):
    """translate + R(scale v), R about x then y then z: a quarter turn about z takes x to y."""
    ground().export(tmp_path / "ground.obj")
    solid = 'kind = "mesh"\nfile = "ground.obj"\nscale = [2, 1, 1]\nrotate_deg = [0, 0, 90]\ntranslate = [0, 0, 0.5]'
    spec = scenes.load(write_scene(tmp_path, solid))
    model, _ = sim.build(spec.scene, rng=np.random.default_rng(0))
    _, vertices, _ = model.solids.meshes[0]
    # (1, -1, 0) scaled to (2, -1, 0), turned to (1, 2, 0), lifted to (1, 2, 0.5).
    assert np.allclose(vertices[1], [1.0, 2.0, 0.5])
    assert np.allclose(np.ptp(vertices, axis=0), [2.0, 4.0, 0.0])


def test_water_lands_on_terrain_read_from_a_file(tmp_path):
    """A drop stream aimed down at a ground mesh from an OBJ file strikes it (impacts, and no
    drop ends below it): the file's terrain is a real solid."""
    ground().export(tmp_path / "ground.obj")
    spec = scenes.load(write_scene(tmp_path, 'kind = "mesh"\nfile = "ground.obj"'))
    rng = np.random.default_rng(1)
    model, state = sim.build(spec.scene, rng=rng)
    impacts = 0
    for _ in range(spec.scene.step_count):
        result = sim.step(model, state, spec.scene.dt, rng=rng)
        state, impacts = result.state, impacts + len(result.events.impacts)
    assert impacts > 100
    water = state.water.live("position")
    assert water[:, 2].min() > -1e-6


def test_a_16_bit_png_heightfield_is_a_dem_with_its_top_row_at_the_far_edge(tmp_path):
    """Grey level g gives z = origin.z + vertical_scale g; the image's top row lies at +y."""
    grid = np.zeros((3, 4), dtype=np.uint16)
    grid[0, :] = 1000  # top row of the image: the far (+y) edge
    Image.fromarray(grid).save(tmp_path / "dem.png")
    assert Image.open(tmp_path / "dem.png").mode.startswith("I;16")
    solid = 'kind = "heightfield"\nfile = "dem.png"\norigin = [-1, -1, 0]\ncell = [0.5, 0.5]\nvertical_scale = 0.001'
    spec = scenes.load(write_scene(tmp_path, solid))
    model, _ = sim.build(spec.scene, rng=np.random.default_rng(0))
    _, vertices, _ = model.solids.meshes[0]
    far = vertices[np.isclose(vertices[:, 1], 0.0)]  # y = -1 + 2 * 0.5
    near = vertices[np.isclose(vertices[:, 1], -1.0)]
    assert np.allclose(far[:, 2], 1.0) and np.allclose(near[:, 2], 0.0)


def test_a_npy_heightfield_keeps_its_rows_along_y(tmp_path):
    grid = np.arange(6, dtype=float).reshape(2, 3)
    np.save(tmp_path / "dem.npy", grid)
    solid = 'kind = "heightfield"\nfile = "dem.npy"\norigin = [0, 0, 1]\ncell = [1, 2]\nvertical_scale = 2.0'
    spec = scenes.load(write_scene(tmp_path, solid))
    model, _ = sim.build(spec.scene, rng=np.random.default_rng(0))
    _, vertices, _ = model.solids.meshes[0]
    assert np.allclose(vertices[:, 2], 1.0 + 2.0 * grid.ravel())
    assert np.allclose(vertices[3], [0.0, 2.0, 1.0 + 2.0 * 3.0])


def test_a_changed_terrain_file_changes_the_scene_hash(tmp_path):
    ground().export(tmp_path / "ground.obj")
    path = write_scene(tmp_path, 'kind = "mesh"\nfile = "ground.obj"')
    before = scenes.load(path).source_hash
    ground(3.0).export(tmp_path / "ground.obj")
    assert scenes.load(path).source_hash != before


def nan_obj(path):
    path.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")


def garbage(path):
    path.write_bytes(b"\x00\xff" * 64)


@pytest.mark.parametrize(
    ("name", "make", "message"),
    [
        ("missing.obj", None, "no such file"),
        ("rock.xyz", lambda p: p.write_text("x"), "unknown file type"),
        ("empty.obj", lambda p: p.write_text(""), "has no triangles"),
        ("points.obj", lambda p: p.write_text("v 0 0 0\nv 1 0 0\n"), "has no triangles"),
        ("nan.obj", nan_obj, "NaN"),
        ("broken.glb", garbage, "cannot read as a mesh"),
        ("folder.obj", lambda p: p.mkdir(), "not a regular file"),
    ],
)
def test_an_unusable_mesh_file_is_one_line_and_exit_2(tmp_path, name, make, message):
    if make is not None:
        make(tmp_path / name)
    path = write_scene(tmp_path, f'kind = "mesh"\nfile = "{name}"')
    result = CliRunner().invoke(app, ["run", str(path), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "solids.0.file" in lines[0] and message in lines[0], result.output
    assert "Traceback" not in result.output


def test_too_large_terrain_is_refused_before_it_is_used(tmp_path, monkeypatch):
    """Files past the triangle, sample or byte limits are refused (limits lowered here)."""
    trimesh.creation.icosphere(subdivisions=2).export(tmp_path / "rock.obj")
    monkeypatch.setattr(terrain, "MAX_TRIANGLES", 100)
    with pytest.raises(scenes.SceneError, match="320 triangles; at most 100"):
        scenes.load(write_scene(tmp_path, 'kind = "mesh"\nfile = "rock.obj"'))
    monkeypatch.setattr(terrain, "MAX_FILE_BYTES", 10)
    with pytest.raises(scenes.SceneError, match="MiB; at most"):
        scenes.load(write_scene(tmp_path, 'kind = "mesh"\nfile = "rock.obj"'))
    np.save(tmp_path / "dem.npy", np.zeros((50, 50)))
    monkeypatch.setattr(terrain, "MAX_FILE_BYTES", 1 << 20)
    monkeypatch.setattr(terrain, "MAX_GRID_SAMPLES", 1000)
    with pytest.raises(scenes.SceneError, match="2500 samples; at most 1000"):
        scenes.load(write_scene(tmp_path, 'kind = "heightfield"\nfile = "dem.npy"\norigin = [0, 0, 0]\ncell = [1, 1]'))


@pytest.mark.parametrize(
    ("solid", "field", "message"),
    [
        ('kind = "mesh"\nfile = "g.obj"\nvertices = [[0, 0, 0]]', "solids.0.vertices", "not both"),
        ('kind = "sphere"\nfile = "g.obj"\ncenter = [0, 0, 0]\nradius = 1', "solids.0.file", "only mesh and"),
        ('kind = "mesh"\nfile = "g.obj"\nscale = [1, 0, 1]', "solids.0.scale", "non-zero"),
        ('kind = "heightfield"\nfile = "rgb.png"\norigin = [0, 0, 0]\ncell = [1, 1]', "solids.0.file", "RGB"),
        ('kind = "mesh"', "solids.0.vertices", "needs vertices and triangles, or a file"),
    ],
)
def test_terrain_fields_are_checked(tmp_path, solid, field, message):
    ground().export(tmp_path / "g.obj")
    Image.fromarray(np.zeros((4, 4, 3), dtype=np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(scenes.SceneError) as error:
        scenes.load(write_scene(tmp_path, solid))
    assert error.value.path == field and message in error.value.message


def test_the_core_reads_no_files():
    """sim.SceneSpec with a mesh file and no vertices says the loader reads it."""
    data = {"name": "x", "duration": 1, "dt": 0.01, "max_particles": 10, "solids": [{"kind": "mesh", "file": "a.obj"}]}
    with pytest.raises(sim.SpecError, match="read by the scene loader"):
        sim.SceneSpec.from_dict(data)


def test_a_large_meshs_grid_finds_the_hits_of_testing_every_triangles_box(rng):
    # A large group is culled through a grid of its triangles' boxes (sweep_grid); it must give
    # each move exactly the earliest hit of testing every box (sweep_boxes), tie-breaks and
    # contacts included: a bumpy ground of 20 000 triangles with a few long cliff faces (the
    # grid's "large" ones), moves from slow mist to 10 m/s drops, starts on and off it.
    from sim.solids.compiled import _triangle_group
    from sim.solids.sweep import sweep_boxes, sweep_grid

    side = 100
    x, y = np.meshgrid(np.linspace(-5, 5, side + 1), np.linspace(-5, 5, side + 1))
    z = 0.3 * np.sin(1.3 * x) * np.cos(0.7 * y)
    vertices = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    k = np.arange(side)[:, None] * (side + 1) + np.arange(side)[None, :]
    quads = k.ravel()
    triangles = np.r_[np.column_stack([quads, quads + 1, quads + side + 2]),
                      np.column_stack([quads, quads + side + 2, quads + side + 1])]  # fmt: skip
    cliff = len(vertices) + np.array([[0, 1, 2], [0, 2, 3]])
    vertices = np.r_[vertices, [[-5, 2, -1], [5, 2, -1], [5, 2, 3], [-5, 2, 3]]]
    group = _triangle_group(0, vertices, np.r_[triangles, cliff])
    assert group.grid is not None and len(group.grid.large) == 2
    n = 4000
    start = rng.uniform(-6, 6, (n, 3))
    start[:, 2] = 0.3 * np.sin(1.3 * start[:, 0]) * np.cos(0.7 * start[:, 1]) + rng.uniform(-0.02, 0.05, n)
    start[: n // 8, 1] = 2 + rng.uniform(-0.05, 0.05, n // 8)  # at the cliff
    path = rng.normal(0, 1, (n, 3)) * np.exp(rng.uniform(np.log(1e-4), np.log(0.08), n))[:, None]
    radius = rng.uniform(1e-5, 3e-3, n)
    rows = np.arange(n)
    geometry, boxes = (group.a, group.normal, group.dual1, group.dual2), (group.low, group.high)
    grid = group.grid
    found = []
    for sweep in ("boxes", "grid"):
        best, chosen = np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
        normal, contact = np.zeros((n, 3)), np.zeros((n, 3))
        if sweep == "boxes":
            sweep_boxes(rows, start, path, radius, radius.max(), *geometry, *boxes, best, chosen, normal, contact)
        else:
            cells = (grid.origin, grid.size, grid.cells, grid.first, grid.members, grid.large)
            seen = np.full(len(group.a), -1, dtype=np.int64)
            sweep_grid(
                rows, start, path, radius, radius.max(), *geometry, *boxes, *cells, seen, best, chosen, normal, contact
            )
        found.append((best, chosen, normal, contact))
    for by_boxes, by_grid in zip(*found):
        assert np.array_equal(by_boxes, by_grid)
    assert 200 < np.isfinite(found[0][0]).sum() < n  # moves that hit and moves that miss
    assert np.isin(found[0][1], len(triangles) + np.arange(2)).any()  # the cliff is hit too
