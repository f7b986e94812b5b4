"""Inputs and the work they ask for, bounded before the work (issue 27, "inputs and work bounds").

Each finding of the issue is a test here, on real files through the real command line: terrain
files and what they name confined to the scene's folder and read only as bounded regular files;
the memory estimate covering what a run takes (the program, recorders, per-step statistics,
terrain); sweep sizes, baseline seeds, step counts and key depth bounded before anything is
built. Bad input ends with one line on stderr naming the file, the field and what is allowed,
exit code 2. Where the issue saw a hang or runaway memory, the command runs in a process of its
own, killed past 30 s or a cap on its resident memory, and its peak (its own ``VmHWM``) is asserted.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import resource
import select
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import SCENES, one_line_error
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image
from typer.testing import CliRunner

from pipeline import runner as run_module
from pipeline import scenes, sweep, terrain
from pipeline.commands import app

cli = CliRunner()
FALLS = [sys.executable, "-c", "from pipeline.entry import main; main()"]
#: No case may take longer (the bar of the issue).
SECONDS = 30.0
GB = 1e9

SCENE = """
name = "t"
duration = 0.02
dt = 0.004
max_particles = 100
[[emitters]]
kind = "nozzle"
position = [0, 0, 2]
direction = [0, 0, -1]
"""
MESH = '[[solids]]\nkind = "mesh"\nfile = "{file}"\n'
#: A ground of two triangles that uses a material ``a``.
PLAIN_OBJ = "v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nusemtl a\nf 1 2 3\nf 1 3 4\n"
GRID = '[[solids]]\nkind = "heightfield"\nfile = "{file}"\norigin = [-5, -5, 0]\ncell = [0.01, 0.01]\n'


@dataclass(frozen=True)
class Outcome:
    """What a ``falls`` process did: exit code, output, peak resident memory, wall time, and
    why it was killed (empty if it ended by itself)."""

    code: int
    stdout: str
    stderr: str
    peak: float
    seconds: float
    killed: str

    def one_line(self, code: int = 2) -> str:
        """The single stderr line of a process that ended by itself with ``code``, no traceback."""
        assert not self.killed, self.killed
        assert self.code == code, (self.code, self.stderr[-2000:])
        assert "Traceback" not in self.stderr + self.stdout
        lines = [line for line in self.stderr.splitlines() if line.strip()]
        assert len(lines) == 1, self.stderr
        return lines[0]


def _high_water(pid: int) -> float:
    """Bytes of the peak resident memory of process ``pid``'s address space (``VmHWM``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return float(line.split()[1]) * 1024.0
    return 0.0


def falls(args: list, folder: Path, cap: float = 2 * GB, timeout: float = SECONDS) -> Outcome:
    """Run ``falls ARGS`` in a process group of its own, killed (SIGKILL, the group) once it has
    run ``timeout`` s or its resident memory passes ``cap`` bytes. Its peak memory is the
    high-water mark of its own address space (``VmHWM``, which starts afresh at ``exec``), read
    as it runs: ``ru_maxrss`` would also count the pages of the forked pytest worker it was
    exec'ed from (hundreds of MB late in a session), and serves only when it ended before the
    first look."""
    out, err = folder / "falls.stdout", folder / "falls.stderr"
    with out.open("wb") as stdout, err.open("wb") as stderr:
        process = subprocess.Popen(
            [*FALLS, *map(str, args)], stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr, start_new_session=True
        )
    started, killed, high = time.monotonic(), "", 0.0
    try:
        while True:
            pid, status, usage = os.wait4(process.pid, os.WNOHANG)
            if pid:
                break
            with contextlib.suppress(OSError, ValueError):
                resident = int(Path(f"/proc/{process.pid}/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")
                high = max(high, _high_water(process.pid), float(resident))
                if resident > cap and not killed:
                    killed = f"resident memory {resident / GB:.2f} GB, past {cap / GB:.2f} GB"
            if time.monotonic() - started > timeout and not killed:
                killed = f"still running after {timeout:g} s"
            if killed:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGKILL)
                pid, status, usage = os.wait4(process.pid, 0)
                break
            time.sleep(0.02)  # the poll's period
    finally:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(process.pid, signal.SIGKILL)  # anything it left in its group
    process.returncode = os.waitstatus_to_exitcode(status)
    return Outcome(
        process.returncode,
        out.read_text(errors="replace"),
        err.read_text(errors="replace"),
        high or usage.ru_maxrss * 1024.0,
        time.monotonic() - started,
        killed,
    )


def bounded(function, seconds: float = 20.0, memory: float = 1 * GB):
    """``function()`` run in a forked child given ``seconds`` (SIGALRM) and ``memory`` bytes of
    address space beyond what it starts with: ("ok", its result) or ("raised", type name,
    message), or ("killed", why) for a child that hung or died. A hang or runaway read fails
    the case instead of the test session."""
    reader, writer = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        try:
            os.close(reader)
            size = int(Path("/proc/self/statm").read_text().split()[0]) * os.sysconf("SC_PAGE_SIZE")
            resource.setrlimit(resource.RLIMIT_AS, (size + int(memory), resource.RLIM_INFINITY))
            signal.alarm(int(seconds))
            try:
                outcome = ("ok", function())
            except BaseException as error:  # what it raised is the outcome
                outcome = ("raised", type(error).__name__, str(error))
            os.write(writer, pickle.dumps(outcome))
        finally:
            os._exit(0)
    os.close(writer)
    data = b""
    deadline = time.monotonic() + seconds + 10
    with os.fdopen(reader, "rb") as stream:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([stream], [], [], 0.5)
            if ready:
                chunk = os.read(stream.fileno(), 1 << 16)
                if not chunk:
                    break
                data += chunk
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    if not data:
        return ("killed", f"wait status {status}: hung past {seconds:g} s or died")
    return pickle.loads(data)


def ground(size: float = 2.0) -> trimesh.Trimesh:
    half = size / 2
    vertices = [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]]
    return trimesh.Trimesh(vertices=vertices, faces=[[0, 1, 2], [0, 2, 3]], process=False)


def gltf(folder: Path, name: str, buffer: str | None = None, image: str | None = None) -> None:
    """``folder/name``: a glTF ground whose first buffer is ``buffer`` (the real one if None)
    and, if ``image`` is given, textured by an image at that URI."""
    files = ground().export(file_type="gltf")
    tree = json.loads(files.pop("model.gltf"))
    for key, data in files.items():
        (folder / key).write_bytes(data)
    if buffer is not None:
        tree["buffers"][0]["uri"] = buffer
    if image is not None:
        tree["images"] = [{"uri": image}]
        tree["textures"] = [{"source": 0}]
        tree["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
        for mesh in tree["meshes"]:
            for primitive in mesh["primitives"]:
                primitive["material"] = 0
    (folder / name).write_text(json.dumps(tree))


def device(path: Path) -> bool:
    """A character device like /dev/zero at ``path`` (needs root); False if it cannot be made."""
    try:
        os.mknod(path, 0o666 | 0o020000, os.makedev(1, 5))
    except (PermissionError, OSError):
        return False
    return True


def sparse(path: Path, size: int = 3 << 30) -> None:
    with path.open("wb") as stream:
        stream.truncate(size)


def scene_file(folder: Path, solid: str, name: str = "scene.toml") -> Path:
    path = folder / name
    path.write_text(SCENE + solid)
    return path


# --- terrain files stay in the scene's folder ------------------------------------------------


@pytest.fixture
def layout(tmp_path):
    """``scene/`` (where the scene file goes, holding ground.obj) beside ``outside/cliff.obj``."""
    (tmp_path / "scene").mkdir()
    (tmp_path / "outside").mkdir()
    ground().export(tmp_path / "outside" / "cliff.obj")
    ground().export(tmp_path / "scene" / "ground.obj")
    return tmp_path


@pytest.mark.parametrize("how", ["dot-dot", "absolute", "symlink out", "folder symlink out", "gltf buffer out"])
def test_terrain_outside_the_scene_folder_is_refused(layout, how):
    # The README: paths are relative to the scene file. `../outside/cliff.obj`, an absolute
    # path, a symlink (or a folder symlink) leading out, or a glTF buffer naming a file out
    # there was read; now one line names the field and the folder, and nothing runs.
    folder = layout / "scene"
    name = {
        "dot-dot": "../outside/cliff.obj",
        "absolute": str(layout / "outside" / "cliff.obj"),
        "symlink out": "link.obj",
        "folder symlink out": "sub/cliff.obj",
        "gltf buffer out": "out.gltf",
    }[how]
    (folder / "link.obj").symlink_to(layout / "outside" / "cliff.obj")
    (folder / "sub").symlink_to(layout / "outside", target_is_directory=True)
    gltf(folder, "out.gltf", buffer="../outside/cliff.obj")
    scene = scene_file(folder, MESH.format(file=name))
    out = layout / "run"
    line = one_line_error(cli.invoke(app, ["run", str(scene), "--sink", "audio", "--out", str(out)]))
    assert str(scene) in line and "solids.0.file" in line, line
    assert "absolute path" in line if how == "absolute" else "outside the scene file's folder" in line, line
    assert not out.exists()


def test_terrain_inside_the_scene_folder_is_read_through_symlinks_and_subfolders(layout):
    folder = layout / "scene"
    (folder / "terrain").mkdir()
    ground(3.0).export(folder / "terrain" / "rock.obj")
    (folder / "alias.obj").symlink_to("terrain/rock.obj")
    gltf(folder / "terrain", "g.gltf")
    for name in ("ground.obj", "terrain/rock.obj", "alias.obj", "terrain/../ground.obj", "terrain/g.gltf"):
        spec = scenes.load(scene_file(folder, MESH.format(file=name)))
        assert len(spec.scene.solids[0].triangles) == 2
    spec = scenes.load(scene_file(folder, MESH.format(file="terrain/g.gltf")))
    assert [name for name, _ in spec.assets] == [
        "terrain/g.gltf",
        *(f"terrain/g.gltf:gltf_buffer_{k}.bin" for k in (0, 1)),
    ]


# --- what a terrain file names: never waited on, never read past its bounds -------------------

#: (scene file, what it names, what happens): "ok" (only geometry is read: materials and
#: textures are never opened) or the words of the one-line refusal.
REFERENCES = {
    "obj-mtllib-fifo": ("mtllib pipe", "ok"),
    "obj-mtllib-device": ("mtllib zero", "ok"),
    "obj-mtllib-sparse": ("mtllib sparse.bin", "ok"),
    "obj-mtllib-outside": ("mtllib ../outside/cliff.obj", "ok"),
    "mtl-map-kd-fifo": ("mtllib texture.mtl", "ok"),
    "gltf-image-fifo": ("image pipe", "ok"),
    "gltf-buffer-fifo": ("buffer pipe", "names 'pipe': not a regular file (a pipe, device or socket)"),
    "gltf-buffer-device": ("buffer zero", "names 'zero': not a regular file (a pipe, device or socket)"),
    "gltf-buffer-sparse": ("buffer sparse.bin", "names 'sparse.bin': 3072 MiB; at most"),
    "gltf-buffer-missing": ("buffer nothing.bin", "names 'nothing.bin': no such file"),
    "gltf-buffer-url": ("buffer http://127.0.0.1:1/x.bin", "is a URL"),
    "mesh-fifo": ("the mesh file is a FIFO", "not a regular file (a pipe, device or socket)"),
    "mesh-device": ("the mesh file is a device", "not a regular file (a pipe, device or socket)"),
    "grid-sparse": ("a 3 GB .npy", "3072 MiB; at most 512 MiB"),
}


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """A folder of one scene per case of :data:`REFERENCES` (with the FIFO, device and 3 GB
    sparse file they name), listed by ``falls scenes`` in one process: its outcome, and the
    cases whose device could not be made (not root)."""
    root = tmp_path_factory.mktemp("references")
    folder, outside = root / "scenes", root / "outside"
    folder.mkdir()
    outside.mkdir()
    ground().export(outside / "cliff.obj")
    os.mkfifo(folder / "pipe")
    os.mkfifo(folder / "mesh-fifo.obj")
    has_device = device(folder / "zero") and device(folder / "mesh-device.obj")
    sparse(folder / "sparse.bin")
    sparse(folder / "grid-sparse.npy")
    plain = PLAIN_OBJ
    (folder / "texture.mtl").write_text("newmtl a\nmap_Kd pipe\n")
    for case, (names, _) in REFERENCES.items():
        kind, _, target = names.partition(" ")
        if case.startswith("obj") or case.startswith("mtl"):
            (folder / f"{case}.obj").write_text(f"{kind} {target}\n{plain}")
            scene_file(folder, MESH.format(file=f"{case}.obj"), f"{case}.toml")
        elif case.startswith("gltf"):
            gltf(folder, f"{case}.gltf", **{kind: target})
            scene_file(folder, MESH.format(file=f"{case}.gltf"), f"{case}.toml")
        elif case.startswith("mesh"):
            scene_file(folder, MESH.format(file=f"{case}.obj"), f"{case}.toml")
        else:
            scene_file(folder, GRID.format(file=f"{case}.npy"), f"{case}.toml")
    outcome = falls(["scenes", folder], root)
    return outcome, set() if has_device else {"obj-mtllib-device", "gltf-buffer-device", "mesh-device"}


@pytest.mark.parametrize("case", list(REFERENCES))
def test_what_a_terrain_file_names_is_never_waited_on_nor_read_past_its_bounds(references, case):
    # An OBJ's mtllib, an .mtl's map_Kd and a glTF's buffer or image naming a FIFO hung; naming
    # /dev/zero or a 3 GB sparse file took RSS past 2 GB in ~20 s. Now materials and textures
    # are never opened, and buffers (like the terrain file itself) are read only as regular
    # files within the size limit: all the cases list in one process, in seconds, in little
    # memory; each unusable one is a line naming its scene file and field.
    outcome, unavailable = references
    if case in unavailable:
        pytest.skip("making a device node needs root")
    assert not outcome.killed, outcome.killed
    assert outcome.seconds < SECONDS and outcome.peak < 1 * GB, (outcome.seconds, outcome.peak)
    assert outcome.code == 2 and "Traceback" not in outcome.stderr, outcome.stderr
    lines = [line for line in outcome.stderr.splitlines() if f"{case}.toml" in line]
    expected = REFERENCES[case][1]
    if expected == "ok":
        assert not lines, lines
    else:
        assert len(lines) == 1 and "solids.0.file" in lines[0] and expected in lines[0], lines


@pytest.mark.timeout(120)
def test_a_run_of_a_mesh_whose_material_is_a_fifo_completes_and_a_fifo_buffer_is_one_line(tmp_path):
    os.mkfifo(tmp_path / "pipe")
    (tmp_path / "m.obj").write_text("mtllib pipe\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    gltf(tmp_path, "b.gltf", buffer="pipe")
    done = cli.invoke(app, ["run", str(scene_file(tmp_path, MESH.format(file="m.obj"))), "--sink", "audio",
                            "--out", str(tmp_path / "a")])  # fmt: skip
    assert done.exit_code == 0, done.output
    scene = scene_file(tmp_path, MESH.format(file="b.gltf"), "b.toml")
    line = one_line_error(cli.invoke(app, ["run", str(scene), "--out", str(tmp_path / "b")]))
    assert "solids.0.file: b.gltf: names 'pipe': not a regular file" in line


#: What a terrain reference may be, and whether each referrer reads it.
TARGETS = ["regular", "fifo", "device", "sparse", "missing", "folder", "symlink-out", "symlink-in"]
REFERRERS = ["mesh", "grid", "gltf-buffer", "gltf-image", "obj-mtllib", "mtl-map-kd"]


def make_target(folder: Path, outside: Path, kind: str, name: str, content: bytes) -> bool:
    """``folder/name`` as ``kind`` of file (a regular one holds ``content``); False if it
    cannot be made here (a device without root)."""
    path = folder / name
    if kind == "regular":
        path.write_bytes(content)
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind == "device":
        return device(path)
    elif kind == "sparse":
        sparse(path)
    elif kind == "folder":
        path.mkdir()
    elif kind == "symlink-out":
        (outside / name).write_bytes(content)
        path.symlink_to(outside / name)
    elif kind == "symlink-in":
        (folder / "real").mkdir(exist_ok=True)
        (folder / "real" / name).write_bytes(content)
        path.symlink_to(Path("real") / name)
    return True


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(referrer=st.sampled_from(REFERRERS), target=st.sampled_from(TARGETS))
def test_terrain_references_are_read_only_as_bounded_regular_files_in_the_folder(referrer, target):
    # Over every kind of target a terrain file or its references can be: a regular file or a
    # symlink to one inside the folder is read; a FIFO, a device, a 3 GB sparse file, a folder,
    # a missing file or a symlink out of the folder is one SceneError naming solids.0.file, in
    # a bounded time and memory; a material or texture is never opened, whatever it is.
    with tempfile.TemporaryDirectory() as temporary:
        folder, outside = Path(temporary) / "scene", Path(temporary) / "outside"
        folder.mkdir()
        outside.mkdir()
        files = ground().export(file_type="gltf")
        buffer = files["gltf_buffer_0.bin"]
        grid = Path(temporary) / "grid.npy"
        np.save(grid, np.zeros((4, 4)))
        plain = PLAIN_OBJ
        if referrer == "mesh":
            made, scene = make_target(folder, outside, target, "t.obj", plain.encode()), MESH.format(file="t.obj")
        elif referrer == "grid":
            made, scene = make_target(folder, outside, target, "t.npy", grid.read_bytes()), GRID.format(file="t.npy")
        elif referrer.startswith("gltf"):
            made = make_target(folder, outside, target, "t.bin", buffer if referrer == "gltf-buffer" else b"\x89PNG")
            gltf(folder, "g.gltf", **({"buffer": "t.bin"} if referrer == "gltf-buffer" else {"image": "t.bin"}))
            scene = MESH.format(file="g.gltf")
        else:
            made = make_target(folder, outside, target, "t.mtl", b"newmtl a\nKd 1 0 0\n")
            if referrer == "mtl-map-kd":
                (folder / "m.mtl").write_text("newmtl a\nmap_Kd t.mtl\n")
            (folder / "m.obj").write_text(f"mtllib {'t.mtl' if referrer == 'obj-mtllib' else 'm.mtl'}\n{plain}")
            scene = MESH.format(file="m.obj")
        if not made:
            return  # no device nodes without root
        path = scene_file(folder, scene)
        outcome = bounded(lambda: type(scenes.load(path).scene.solids[0]).__name__)
    assert outcome[0] != "killed", outcome
    if target in ("regular", "symlink-in") or referrer in ("gltf-image", "obj-mtllib", "mtl-map-kd"):
        assert outcome[0] == "ok", outcome
    else:
        assert outcome[0] == "raised" and outcome[1] == "SceneError" and "solids.0.file" in outcome[2], outcome


# --- the memory estimate ----------------------------------------------------------------------


def rain(folder: Path, drops: int = 100_000, mesh: str = "") -> Path:
    """A scene launching ``drops`` drops over a 20 x 20 m square in 0.1 s (25 steps)."""
    path = folder / "rain.toml"
    path.write_text(
        f"""
name = "rain"
duration = 0.1
dt = 0.004
max_particles = {drops}
[bounds]
min = [-30, -30, -30]
max = [30, 30, 40]
[mist]
enabled = false
[recording]
fps = 250
[[emitters]]
kind = "area"
center = [0, 0, 3]
size = [20, 20]
rate = {drops * 10}
{mesh}"""
    )
    return path


def test_a_run_stays_within_the_memory_its_estimate_allows(tmp_path):
    # `--max-memory 2.5` with a 2.0 GB estimate took RSS past 3 GB: the estimate counted the
    # drops' stepping only, not the program itself (~0.4 GB) nor what the recorders take per
    # drawn drop (~450 B with rerun and MCAP, every step recorded). Now a run given just its
    # estimate completes within it, and one given less is refused, naming the biggest part.
    scene = rain(tmp_path)
    sinks = ("rerun", "mcap")
    asked = scenes.work(scenes.load(scene), sinks)
    assert set(asked["needs"]) == set(scenes.Need)
    old = asked["water"] * scenes.WATER_BYTES  # what the estimate was
    limit = math.ceil(asked["memory"] / 1e7) / 100  # GB, rounded up
    args = ["run", scene, *(f"--sink={s}" for s in sinks)]
    outcome = falls([*args, "--max-memory", limit, "--out", tmp_path / "a"], tmp_path, cap=limit * GB + 0.5 * GB)
    assert outcome.code == 0 and not outcome.killed, outcome.stderr[-2000:]
    assert outcome.peak <= limit * GB, (outcome.peak, limit)
    for below in (math.ceil(old / 1e7 + 3) / 100, limit - 0.05):  # what the old estimate let pass; just below
        line = one_line_error(
            cli.invoke(app, [*map(str, args), "--max-memory", str(below), "--out", str(tmp_path / "b")])
        )
        assert "max_particles: the run may need" in line and "the program 0.45 GB" in line, line
        assert f"at most {below:.1f} GB (raise the limit with --max-memory)" in line, line
    assert not (tmp_path / "b").exists()


def test_a_heightfield_is_counted_from_its_header_before_it_is_decoded(tmp_path):
    # A 4097 x 4097 heightfield with `--max-memory 1` took RSS past 3 GB: terrain was not in the
    # estimate. Its samples (a .npy header, a PNG's size) are now counted against the limit
    # before it is decoded: one line naming the field, in little memory.
    np.save(tmp_path / "dem.npy", np.zeros((4097, 4097), dtype=np.uint8))
    Image.fromarray(np.zeros((4097, 4097), dtype=np.uint16)).save(tmp_path / "dem.png")
    for name in ("dem.npy", "dem.png"):
        scene = scene_file(tmp_path, GRID.format(file=name), f"{name}.toml")
        outcome = falls(["run", scene, "--max-memory", "1", "--out", tmp_path / "out"], tmp_path, cap=1 * GB)
        line = outcome.one_line()
        assert "solids.0.file" in line and "4097 x 4097 grid needs about 16.79 GB" in line and "--max-memory" in line
        assert outcome.peak < 1 * GB and outcome.seconds < SECONDS
        assert not (tmp_path / "out").exists()


def test_terrain_read_joins_the_memory_estimate(tmp_path):
    # Terrain read from a file is counted in the run's estimate by its triangles and vertices
    # (a heightfield by its samples); where it is the largest need, the refusal names the solid.
    trimesh.creation.icosphere(subdivisions=4).export(tmp_path / "rock.obj")  # 5 120 triangles, 2 562 vertices
    spec = scenes.load(scene_file(tmp_path, MESH.format(file="rock.obj")))
    asked = scenes.work(spec, ("audio",))
    assert asked["needs"][scenes.Need.TERRAIN] == 5120 * terrain.TRIANGLE_BYTES + 2562 * terrain.VERTEX_BYTES
    with pytest.raises(scenes.SceneError, match=r"solids\.0: the run may need"):
        scenes.check_work(spec, scenes.Limits(memory=asked["memory"] - 1), ("audio",))
    # A mesh file's decoding is judged from its size before trimesh is given it.
    with pytest.raises(scenes.SceneError, match=r"solids.0.file: decoding rock.obj needs about .* --max-memory"):
        scenes.load(tmp_path / "scene.toml", limits=scenes.Limits(memory=scenes.PROCESS_BYTES + 1e5))


# --- work bounds checked before anything is built -----------------------------------------------


def test_a_huge_sweep_is_refused_by_multiplying_its_lengths(tmp_path):
    # 1000 x 1000 x 1000 values: the product was listed before it was refused (RSS past 3 GB in
    # 11 s). Now the lengths are multiplied first.
    out = tmp_path / "sweep"
    args = ["sweep", SCENES / "fountain.toml", "--set", "duration=1:1000", "--set", "dt=1:1000", "--set",
            "seed=1:1000", "--out", out]  # fmt: skip
    outcome = falls(args, tmp_path, cap=1 * GB)
    line = outcome.one_line()
    assert "1,000 (duration) x 1,000 (dt) x 1,000 (seed)" in line and "1,000,000,000 members" in line, line
    assert f"at most {sweep.MAX_MEMBERS:,}" in line
    assert outcome.peak < 0.5 * GB and outcome.seconds < SECONDS
    assert not out.exists()


def test_a_sweep_of_many_seeds_is_refused_before_they_are_spawned():
    args = ["sweep", str(SCENES / "fountain.toml"), "--set", "duration=0.1,0.2", "--seeds", "100000000"]
    assert "200,000,000 members" in one_line_error(cli.invoke(app, args))


def test_a_baseline_of_a_million_seeds_is_refused_before_any_run_is_prepared(tmp_path):
    # A baseline whose seeds list is 10^6 long was still preparing after 90 s.
    folder = tmp_path / "baselines"
    folder.mkdir()
    document = {"scene": "fountain", "scene_sha256": "x", "duration": 3.0, "platform": {}, "seeds": list(range(10**6)),
                "runs": {}, "aggregate": {}}  # fmt: skip
    (folder / "fountain.json").write_text(json.dumps(document))
    outcome = falls(["check", SCENES / "fountain.toml", "--baseline", folder], tmp_path, cap=1 * GB)
    line = outcome.one_line()
    assert str(folder / "fountain.json") in line, line
    assert "seeds: 1,000,000 seeds; a baseline holds at most 1,000" in line, line
    assert outcome.seconds < SECONDS and outcome.peak < 1 * GB
    line = one_line_error(cli.invoke(app, ["baseline", str(SCENES / "fountain.toml"), "--seeds", "1001",
                                           "--baseline", str(tmp_path / "new")]))  # fmt: skip
    assert "--seeds" in line and "1000" in line
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize(("dt", "duration"), [("1e-9", "10000"), ("1e-6", "100")], ids=["72.8-TiB", "1e8-steps"])
def test_steps_past_the_memory_are_refused_before_any_schedule_is_built(tmp_path, dt, duration):
    # `dt = 1e-9`, `duration = 10000` with --max-steps raised: a traceback allocating 72.8 TiB
    # for the frame schedule. Everything sized by the steps (the per-step statistics, the frame
    # schedules) is in the estimate, checked before anything is allocated: one line on dt.
    args = ["run", SCENES / "fountain.toml", "--set", f"dt={dt}", "--set", f"duration={duration}",
            "--max-steps", 10**14, "--out", tmp_path / "out"]  # fmt: skip
    outcome = falls(args, tmp_path, cap=1 * GB)
    line = outcome.one_line()
    assert "fountain.toml: dt: the run may need" in line and "per-step statistics" in line and "--max-memory" in line
    assert outcome.peak < 1 * GB and not (tmp_path / "out").exists()


def test_the_runner_checks_the_steps_before_it_builds_a_frame_schedule(tmp_path, monkeypatch):
    from pipeline import frames

    def never(*args):
        raise AssertionError("a schedule was built before the work was checked")

    monkeypatch.setattr(frames, "frame_steps", never)
    monkeypatch.setattr(run_module, "Framer", never)
    spec = scenes.load(SCENES / "fountain.toml", ("dt=1e-9", "duration=10000"))
    with pytest.raises(scenes.SceneError, match=r"dt: the run may need"):
        run_module.run(spec, tmp_path / "out", sinks=("audio",), limits=scenes.Limits(steps=10**14))
    assert not (tmp_path / "out").exists()
    assert scenes.frames_at_most(10**13, 1e-9, 60.0) == 600_002


def test_frames_at_most_bounds_the_schedules_it_stands_for():
    from pipeline.frames import frame_steps

    for steps, dt, fps in [(1, 0.004, 60), (750, 0.004, 60), (750, 0.004, 250), (750, 0.004, 1000), (999, 0.0013, 7)]:
        assert int(frame_steps(steps, dt, fps).sum()) <= scenes.frames_at_most(steps, dt, fps) <= steps


# --- nesting ------------------------------------------------------------------------------------


def test_a_scene_with_a_key_20000_levels_deep_is_refused_at_once(tmp_path):
    # A 40 kB scene with a dotted key 20 000 levels deep was refused only after 77 s and 1.7 GB
    # (tomllib's work grows with the square of the depth). It is now refused before parsing.
    scene = tmp_path / "deep.toml"
    scene.write_text((SCENES / "fountain.toml").read_text() + "\n" + "a" + ".a" * 20_000 + " = 1\n")
    assert scene.stat().st_size > 40_000
    outcome = falls(["run", scene, "--out", tmp_path / "out"], tmp_path, cap=1 * GB)
    line = outcome.one_line()
    assert str(scene) in line and "nested too deeply: a key of 20,001 parts" in line and "at most 32" in line, line
    assert outcome.seconds < 15 and outcome.peak < 0.5 * GB


@pytest.mark.parametrize(
    "text",
    [
        "[" + ".".join(["t"] * 40) + "]\nx = 1",
        ".".join(['"q"'] * 40) + " = 1",
        "x = {" + " . ".join(["k"] * 40) + " = 1}",
        "[[" + ".".join(["emitters"] * 33) + "]]",
    ],
    ids=["table-header", "quoted-parts", "inline-table", "array-of-tables"],
)
def test_every_kind_of_long_key_is_refused_before_parsing(tmp_path, monkeypatch, text):
    import tomllib

    def never(*args, **kwargs):
        raise AssertionError("tomllib was given the text")

    scene = tmp_path / "deep.toml"
    scene.write_text(f"name = 'x'\n{text}\n")
    monkeypatch.setattr(tomllib, "loads", never)
    line = one_line_error(cli.invoke(app, ["run", str(scene), "--out", str(tmp_path / "out")]))
    assert "nested too deeply: a key of" in line and "(line 2)" in line, line


def test_dots_in_strings_comments_and_numbers_are_not_keys():
    fountain = (SCENES / "fountain.toml").read_text()
    dotted = ".".join(["a"] * 100)
    text = fountain.replace('description = "', f'description = "{dotted} ', 1) + f"\n# {dotted}\n"
    text = text.replace("seed = 7", f"seed = 7\n[recording]\nregion_min = [-1.5, -2.5e-3, -3.0]  # {dotted}", 1)
    spec = scenes.load_text(text.replace('name = "fountain"', f'name = "fountain"\n# """ {dotted}', 1))
    assert spec.scene.description.startswith(dotted)
    assert scenes.load_text(
        f"name = 'x'\nduration = 1\ndt = 0.01\nmax_particles = 10\ndescription = '''\n{dotted}\n'''"
    )


@pytest.mark.parametrize(
    "override",
    ["a" + ".a" * 20_000 + "=1", "description={" + "a." * 20_000 + "a = 1}", "description={" + '"q".' * 50 + "q = 1}"],
    ids=["path", "value-dotted-key", "value-quoted-key"],
)
def test_a_deep_set_path_or_value_is_one_line(tmp_path, override):
    started = time.monotonic()
    result = cli.invoke(app, ["run", str(SCENES / "fountain.toml"), "--set", override, "--out", str(tmp_path / "o")])
    line = one_line_error(result)
    assert line.startswith("falls: --set") and "nested too deeply" in line and len(line) < 200, line
    assert time.monotonic() - started < 10
