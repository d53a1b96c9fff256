"""Scan gallery authoring: formats, units, files and hashes, bad input, crash safety."""
from __future__ import annotations

import json
import shlex
import shutil
import time

import numpy as np
import pytest
import trimesh
from PIL import Image

from core import gallery as gallery_mod
from core.errors import GalleryError
from core.gallery import Gallery, sha256_file
from core.gallery_symmetry import parse_symmetry, rotation_error_deg, symmetry_rotations


@pytest.fixture(scope="session")
def small_gallery(ycb_dir, tmp_path_factory) -> Gallery:
    """Two YCB scans, built once per session."""
    root = tmp_path_factory.mktemp("gallery") / "g"
    g = Gallery.create(root)
    g.add(ycb_dir / "YcbTomatoSoupCan" / "model.obj", name="Tomato soup can", symmetry="rotational:Z")
    g.add(ycb_dir / "YcbPowerDrill" / "model.obj", name="Power drill")
    return g


def _copy(g: Gallery, tmp_path) -> Gallery:
    shutil.copytree(g.root, tmp_path / "copy")
    return Gallery.open(tmp_path / "copy")


def _box_mm(path, extents_mm=(60.0, 40.0, 20.0)):
    trimesh.creation.box(extents_mm).export(path)
    return path


def test_add_scan_writes_every_file_with_hashes(small_gallery, ycb_dir):
    g = Gallery.open(small_gallery.root)
    e = g.get("tomato-soup-can")
    assert e.symmetry == "rotational:Z" and e.unit == "m" and e.up_axis == "Z"
    for role in ("mesh", "occluder", "proxy", "points", "thumbnail"):
        for rel in e.paths(role):
            assert sha256_file(g.root / rel) == next(f.sha256 for f in e.files if f.path == rel)
    source = trimesh.load(ycb_dir / "YcbTomatoSoupCan" / "model.obj", force="mesh")
    mesh = trimesh.load(g.root / e.path("mesh"), force="mesh")
    # Metres, source coordinates kept: world_from_object maps source-mesh coordinates.
    np.testing.assert_allclose(mesh.bounds, source.bounds, atol=1e-6)
    assert np.allclose(e.mesh_from_source, np.eye(4))
    assert e.size_m == pytest.approx(source.extents.max(), rel=1e-6)
    occ = trimesh.load(g.root / e.path("occluder"), force="mesh")
    assert occ.is_watertight and len(occ.faces) < len(source.faces)
    assert occ.volume == pytest.approx(source.convex_hull.volume, rel=0.15)  # a can is nearly convex
    assert Image.open(g.root / e.path("thumbnail")).size == (256, 256)
    assert e.id in e.summary() and "rotational:Z" in e.summary()
    assert g.check() == []


def test_stable_poses_rest_on_the_plane(small_gallery):
    model = small_gallery.load_model("tomato-soup-can")
    assert model is small_gallery.load_model("tomato-soup-can")  # cached
    assert 2 <= len(model.stable_probs) <= 4 and model.stable_probs.sum() <= 1.0 + 1e-9
    for tf in model.stable_transforms:
        rest = model.points @ tf[:3, :3].T + tf[:3, 3]
        assert rest[:, 2].min() == pytest.approx(0.0, abs=2e-3)
    # A soup can stands on either end or lies on its side; with rotational:Z every side pose is merged into one.
    ups = np.array([tf[:3, :3].T @ [0, 0, 1] for tf in model.stable_transforms])
    assert np.sum(np.abs(ups[:, 2]) > 0.95) == 2 and np.sum(np.abs(ups[:, 2]) < 0.2) == 1
    drill = small_gallery.load_model("power-drill")
    assert drill.entry.proxy_method == "vhacd" and len(drill.entry.paths("proxy")) >= 2


def test_formats_units_and_up_axis(tmp_path):
    g = Gallery.create(tmp_path / "g")
    for suffix in (".obj", ".ply", ".stl"):
        e = g.add(_box_mm(tmp_path / f"box{suffix}"), name=f"box {suffix[1:]}", unit="mm", proxy="hull")
        np.testing.assert_allclose(sorted(e.extents_m), [0.02, 0.04, 0.06], atol=1e-9)
        assert e.unit == "mm" and e.metres_per_unit == 0.001
    glb = g.add(_box_mm(tmp_path / "box.glb"), unit="mm", proxy="hull")
    assert glb.up_axis == "Y"  # glTF is Y-up: source y becomes mesh z
    np.testing.assert_allclose(glb.extents_m, [0.06, 0.02, 0.04], atol=1e-9)
    sized = g.add(_box_mm(tmp_path / "big.stl"), name="sized", size_m=0.3, up="Z", proxy="hull")
    assert sized.size_m == pytest.approx(0.3) and sized.unit == "scaled"
    np.testing.assert_allclose(np.asarray(sized.mesh_from_source)[:3, :3], np.eye(3) * 0.005)
    box = trimesh.creation.box((0.1, 0.05, 0.02))
    e = g.add_mesh(box.vertices, box.faces, "Blender cube", source_label="Cube (Blender)", proxy="hull")
    assert e.id == "blender-cube" and e.source_file == "Cube (Blender)"
    assert e.detected_symmetry == "n-fold:X:2,n-fold:Y:2,n-fold:Z:2"
    assert "looks alike under n-fold:X:2,n-fold:Y:2,n-fold:Z:2" in e.summary()
    assert [x.id for x in Gallery.open(g.root).entries] == [x.id for x in g.entries]
    assert g.check() == []


def _write(path, content):
    (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
    return path


_CLOUD_PLY = ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
              "end_header\n0 0 0\n1 1 1\n")


@pytest.mark.parametrize("make, message", [
    (lambda p: p / "missing.obj", "not found"),
    (lambda p: _write(p / "empty.obj", ""), "no triangles"),
    (lambda p: _write(p / "junk.ply", b"ply\nformat nonsense\n\x00\x01"), "cannot read"),
    (lambda p: _write(p / "cloud.ply", _CLOUD_PLY), "no triangles"),
    (lambda p: _write(p / "flat.obj", "v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n"), "zero size"),
    (lambda p: _box_mm(p / "mm.obj", (60.0, 40.0, 20.0)), "--unit mm"),
    (lambda p: _box_mm(p / "tiny.obj", (0.001, 0.002, 0.001)), "not a plausible object size"),
    (lambda p: _write(p / "f.txt", "hello"), "unsupported mesh format"),
])
def test_bad_sources_raise_specific_errors(tmp_path, make, message):
    g = Gallery.create(tmp_path / "g")
    with pytest.raises(GalleryError, match=message):
        g.add(make(tmp_path), proxy="hull")
    assert Gallery.open(g.root).entries == [] and g.check() == []


def test_a_failed_first_add_creates_no_gallery(tmp_path):
    folder = tmp_path / "new" / "g"
    with pytest.raises(GalleryError, match="no triangles"):
        Gallery.open_or_create(folder).add(_write(tmp_path / "empty.obj", ""), proxy="hull")
    assert not (tmp_path / "new").exists()
    with pytest.raises(GalleryError, match="not a folder"):
        Gallery.open_or_create(_write(tmp_path / "file", "x"))
    g = Gallery.open_or_create(folder)
    g.add(_box_mm(tmp_path / "box.obj"), unit="mm", proxy="hull")
    assert [e.id for e in Gallery.open(folder).entries] == ["box"] and g.check() == []


def test_a_scan_in_cm_or_mm_is_refused_with_the_units_that_fit_unless_its_unit_is_given(ycb_dir, tmp_path):
    """Read as metres, a scan in cm or mm is 100 or 1000 times too big; the error lists the units that make it a
    scanned object's size, with that size. A large object (a sofa) needs its unit or size said, and is then added."""
    def scaled(name, factor):
        mesh = trimesh.load(ycb_dir / name / "model.obj", force="mesh")
        mesh.apply_scale(factor)
        mesh.export(tmp_path / f"{name}-{factor}.ply")
        return tmp_path / f"{name}-{factor}.ply"

    g = Gallery.create(tmp_path / "g")
    brick = scaled("YcbFoamBrick", 100)  # 7.5 × 9.05 × 5.4 units
    with pytest.raises(GalleryError, match=r"9\.045 m across read as metres \(no unit given\).*: pass its unit, "
                                           r"--unit cm \(9\.05 cm across\) or --unit mm \(0\.905 cm across\), or its "
                                           r"real size with --size-m; --unit m if it really is 9\.05 m across"):
        g.add(brick, proxy="hull")
    with pytest.raises(GalleryError, match=r"--unit cm \(21\.3 cm across\) or --unit mm \(2\.13 cm across\), or "
                                           r"its real size with --size-m$"):  # 21 m: no --unit m
        g.add(scaled("YcbCrackerBox", 100), proxy="hull")
    with pytest.raises(GalleryError, match=r"pass its unit, --unit mm \(21\.3 cm across\), or its real size"):
        g.add(scaled("YcbCrackerBox", 1000), proxy="hull")
    assert g.add(brick, unit="cm", proxy="hull").size_m == pytest.approx(0.09045, abs=1e-5)
    sofa = _box_mm(tmp_path / "sofa.obj", (2.2, 0.9, 0.8))
    with pytest.raises(GalleryError, match=r"--unit m if it really is 2\.2 m across"):
        g.add(sofa, proxy="hull")
    assert g.add(sofa, unit="m", proxy="hull").size_m == pytest.approx(2.2)
    assert g.add(sofa, name="sized sofa", size_m=2.2, proxy="hull").size_m == pytest.approx(2.2)
    assert [e.id for e in g.entries] == ["ycbfoambrick-100", "sofa", "sized-sofa"]


def test_bad_arguments_and_duplicates(tmp_path):
    g = Gallery.create(tmp_path / "g")
    src = _box_mm(tmp_path / "box.obj")
    g.add(src, unit="mm", proxy="hull")
    with pytest.raises(GalleryError, match="already has an entry 'box'.*--replace"):
        g.add(src, unit="mm", proxy="hull")
    with pytest.raises(GalleryError, match="either a unit or a real size"):
        g.add(src, unit="mm", size_m=0.2, entry_id="b2", proxy="hull")
    with pytest.raises(GalleryError, match="bad symmetry"):
        g.add(src, unit="mm", symmetry="spherical", entry_id="b3", proxy="hull")
    with pytest.raises(GalleryError, match="bad entry id"):
        g.add(src, unit="mm", entry_id="Bad Id!", proxy="hull")
    with pytest.raises(GalleryError, match="bad up axis"):
        g.add(src, unit="mm", up="W", entry_id="b4", proxy="hull")
    first = g.get("box")
    time.sleep(1.1)
    again = g.add(src, unit="mm", replace=True, proxy="hull")
    assert again.created == first.created and again.updated > first.updated
    assert [e.id for e in Gallery.open(g.root).entries] == ["box"] and g.check() == []
    g.remove("box")
    assert Gallery.open(g.root).entries == [] and not (g.root / "entries" / "box").exists()
    with pytest.raises(GalleryError, match="no entry 'box'"):
        g.remove("box")


def test_open_rejects_missing_corrupt_and_newer_galleries(tmp_path):
    with pytest.raises(GalleryError, match="no gallery"):
        Gallery.open(tmp_path / "nothing")
    g = Gallery.create(tmp_path / "g")
    with pytest.raises(GalleryError, match="already a gallery"):
        Gallery.create(g.root)
    index = g.root / "gallery.json"
    data = json.loads(index.read_text())
    index.write_text(json.dumps({**data, "schema_version": 2}))
    with pytest.raises(GalleryError, match="newer"):
        Gallery.open(g.root)
    index.write_text('{"schema_version": 1, "entries": [')
    with pytest.raises(GalleryError, match="not a valid gallery index"):
        Gallery.open(g.root)


@pytest.mark.parametrize("entries, message", [
    ({"a": 1}, r"malformed: 'entries' is a dict, not a list"),
    (["a"], r"malformed entry at entries\[0\] \(a str, not an object\)"),
    ("abc", r"malformed: 'entries' is a str, not a list"),
    ([{"id": "a"}], r"malformed entry at entries\[0\] \(.*missing"),
])
def test_open_names_the_malformed_part_of_the_index(tmp_path, entries, message):
    g = Gallery.create(tmp_path / "g")
    (g.root / "gallery.json").write_text(json.dumps({"schema_version": 1, "entries": entries}))
    with pytest.raises(GalleryError, match=r"gallery\.json .*" + message + ".*restore it from a backup"):
        Gallery.open(g.root)


def test_crash_mid_add_leaves_the_index_intact(tmp_path, monkeypatch):
    g = Gallery.create(tmp_path / "g")
    src = _box_mm(tmp_path / "box.obj")
    g.add(src, unit="mm", proxy="hull")
    before = (g.root / "gallery.json").read_bytes()

    # Crash while the entry's files are being written: the temp folder is cleaned up, nothing else changes.
    def broken_save(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(gallery_mod.np, "savez_compressed", broken_save)
    with pytest.raises(KeyboardInterrupt):
        g.add(src, unit="mm", entry_id="second", proxy="hull")
    monkeypatch.undo()
    assert (g.root / "gallery.json").read_bytes() == before
    assert Gallery.open(g.root).check() == [] and [e.id for e in g.entries] == ["box"]

    # Crash after the entry folder is in place but before the index is written: the index is unchanged and
    # check reports the orphan; adding again repairs it.
    def dying_write(path, data):
        raise SystemExit("power cut")

    monkeypatch.setattr(gallery_mod.atomic, "write_json", dying_write)
    with pytest.raises(SystemExit):
        g.add(src, unit="mm", entry_id="second", proxy="hull")
    monkeypatch.undo()
    assert (g.root / "gallery.json").read_bytes() == before
    reopened = Gallery.open(g.root)
    assert [e.id for e in reopened.entries] == ["box"]
    problems = reopened.check()
    assert len(problems) == 1 and "orphan" in str(problems[0]) and "entries/second" in str(problems[0])
    reopened.add(src, unit="mm", entry_id="second", proxy="hull")
    assert reopened.check() == []
    # A hard kill mid-write leaves a temp folder behind: check names it too.
    (g.root / "entries" / ".tmp-third-1234").mkdir()
    assert "interrupted add" in str(Gallery.open(g.root).check()[0])


def test_check_reports_changed_and_missing_files(small_gallery, tmp_path):
    g = _copy(small_gallery, tmp_path)
    e = g.get("power-drill")
    with open(g.root / e.path("occluder"), "ab") as f:
        f.write(b"\0")
    (g.root / e.path("thumbnail")).unlink()
    problems = [str(p) for p in g.check()]
    assert len(problems) == 2
    assert any("occluder.ply" in p and "sha256" in p and "--replace" in p for p in problems)
    assert any("thumbnail.png" in p and "missing" in p for p in problems)
    (g.root / e.path("points")).write_bytes(b"not an npz")
    with pytest.raises(GalleryError, match="cannot read .*points.npz.*--replace"):
        g.load_model("power-drill")


def test_repair_hint_is_the_add_that_rebuilds_the_entry_as_it_is(tmp_path):
    """Every option that shapes the entry is in the hint, the id included (it need not come from the name)."""
    g = Gallery.create(tmp_path / "g")
    src = _box_mm(tmp_path / "box.obj")
    sized = g.add(src, name="Tea box", entry_id="box-7", size_m=0.3, up="Y", symmetry="n-fold:Z:2", proxy="hull")
    inch = g.add(src, unit="in", proxy="hull")

    def command(e):
        return shlex.split(g.repair_hint(e).removeprefix("re-run ").split("; or remove it: ")[0])

    assert command(sized) == ["gallery", "add", str(src), "--gallery", str(g.root), "--name", "Tea box", "--id",
                              "box-7", "--size-m", "0.3", "--up=Y", "--symmetry", "n-fold:Z:2", "--proxy", "hull",
                              "--replace"]
    assert command(inch)[3:] == ["--gallery", str(g.root), "--name", "box", "--id", "box", "--unit", "in", "--up=Z",
                                 "--proxy", "hull", "--replace"]
    assert g.repair_hint(inch).endswith(f"or remove it: gallery remove box --gallery {g.root}")
    src.unlink()
    assert command(inch)[2] == "FILE" and f"({str(src)!r} is not a file here)" in g.repair_hint(inch)


def test_check_reports_an_id_listed_twice(tmp_path):
    """A hand-merged index listing one id twice still opens (the last record is used); check says so, and the
    repair (re-adding it) writes the index with one record."""
    g = Gallery.create(tmp_path / "g")
    g.add(_box_mm(tmp_path / "box.obj"), unit="mm", proxy="hull")
    g.add(_box_mm(tmp_path / "cup.obj", (80.0, 80.0, 100.0)), unit="mm", proxy="hull")
    index = g.root / "gallery.json"
    data = json.loads(index.read_text())
    stale = {**data["entries"][0], "name": "stale box", "size_m": 9.0}
    index.write_text(json.dumps({**data, "entries": [stale] + data["entries"]}))
    opened = Gallery.open(g.root)
    assert [e.id for e in opened.entries] == ["box", "cup"] and opened.get("box").name == "box"
    (problem,) = opened.check()
    assert problem.entry_id == "box" and problem.path == "gallery.json"
    assert "listed 2 times (entries[0], entries[1]); the last record is the one used" in problem.message
    assert "--id box" in problem.repair
    opened.add(tmp_path / "box.obj", unit="mm", replace=True, proxy="hull")
    assert [e["id"] for e in json.loads(index.read_text())["entries"]] == ["box", "cup"]
    assert opened.check() == [] and Gallery.open(g.root).check() == []


def test_open_of_twenty_entries_is_lazy_and_fast(small_gallery, tmp_path):
    g = _copy(small_gallery, tmp_path)
    data = json.loads((g.root / "gallery.json").read_text())
    template = data["entries"][0]
    data["entries"] = [{**template, "id": f"copy-{i}"} for i in range(20)]
    (g.root / "gallery.json").write_text(json.dumps(data))
    t0 = time.perf_counter()
    opened = Gallery.open(g.root)
    assert time.perf_counter() - t0 < 0.5
    assert len(opened.entries) == 20 and opened._models == {}


def test_symmetry_encoding():
    assert parse_symmetry("none") == []
    assert len(symmetry_rotations("n-fold:Z:4")) == 4
    assert len(symmetry_rotations("n-fold:Z:2,n-fold:X:2")) == 4
    rz = trimesh.transformations.rotation_matrix(np.radians(93.0), [0, 0, 1])[:3, :3]
    assert rotation_error_deg(rz, np.eye(3), "none") == pytest.approx(93.0, abs=1e-6)
    assert rotation_error_deg(rz, np.eye(3), "n-fold:Z:4") == pytest.approx(3.0, abs=1e-6)
    assert rotation_error_deg(rz, np.eye(3), "rotational:Z") < 0.6
    with pytest.raises(GalleryError):
        parse_symmetry("n-fold:Z:1")


def test_symmetry_axis_may_be_a_direction():
    from core.gallery_symmetry import normalise_symmetry
    assert normalise_symmetry("n-fold:-0.6/-0.8/0:2") == "n-fold:0.6/0.8/0:2"  # a turn about -a is one about a
    assert normalise_symmetry("rotational:0/0/3") == "rotational:Z"
    (kind, axis, order), = parse_symmetry("n-fold:1/1/0:2")
    np.testing.assert_allclose(axis, [2 ** -0.5, 2 ** -0.5, 0.0])
    flip = trimesh.transformations.rotation_matrix(np.pi, [1, 1, 0])[:3, :3]
    assert rotation_error_deg(flip, np.eye(3), "n-fold:1/1/0:2") < 1e-6
    assert rotation_error_deg(flip, np.eye(3), "n-fold:X:2") == pytest.approx(90.0, abs=1e-6)
    for bad in ("n-fold:0/0/0:2", "n-fold:1/2:2", "rotational:1/x/0", "n-fold:nan/0/1:2"):
        with pytest.raises(GalleryError):
            parse_symmetry(bad)


def test_detected_symmetry_follows_a_box_that_is_not_aligned_with_its_file(tmp_path):
    """A box turned 40° about Z in its file is still a box: its half turns about its own horizontal axes are found."""
    from scipy.spatial import cKDTree
    from core.gallery_symmetry import detect_symmetry
    box = trimesh.creation.box((0.03, 0.08, 0.06))
    box.apply_transform(trimesh.transformations.rotation_matrix(np.radians(40.0), [0, 0, 1]))
    samples, _ = trimesh.sample.sample_surface(box, 20000, seed=0)
    found = parse_symmetry(detect_symmetry(samples, cKDTree(samples), np.zeros(3), 0.0015))
    axes = [a for kind, a, order in found if kind == "n-fold" and order == 2]
    own = [trimesh.transformations.rotation_matrix(np.radians(40.0), [0, 0, 1])[:3, :3] @ e for e in np.eye(3)]
    assert any(abs(a @ own[2]) > 0.999 for a in axes)  # Z, as before
    assert any(abs(a @ own[0]) > 0.999 or abs(a @ own[1]) > 0.999 for a in axes)  # one of its turned axes
    assert not any(abs(a @ [1.0, 0.0, 0.0]) > 0.99 for a in axes)  # the file's X is no symmetry axis of it
    for a in axes:  # every term found is a true symmetry
        turned = samples @ trimesh.transformations.rotation_matrix(np.pi, a)[:3, :3].T
        assert np.mean(cKDTree(samples).query(turned)[0]) < 0.0015


def test_solid_interior_is_the_solid_eroded_by_a_depth():
    from core.gallery_mesh import SolidGrid
    occupied = np.zeros((12, 12, 12), bool)
    occupied[1:11, 1:11, 1:11] = True  # a 10-voxel cube, 1 cm voxels
    solid = SolidGrid(occupied, np.zeros(3), 0.01)
    assert solid.volume_m3 == pytest.approx(1e-3)
    inner = solid.interior(0.015)  # 1.5 cm: two voxels
    assert inner.volume_m3 == pytest.approx(6**3 * 1e-6)
    assert inner.contains(np.array([[0.06, 0.06, 0.06]]))[0] and not inner.contains(np.array([[0.025, 0.06, 0.06]]))[0]
    assert solid.interior(0.0).volume_m3 == solid.volume_m3


def test_every_rest_holds_the_centre_of_mass_and_nearby_rests_stay_apart():
    """A 20 cm post whose bottom is a shallow roof (ridge 3 mm below the edges, nearly under the centre of mass):
    it can stand on either slope, 3.6° and 3.3° off level. Both are rests of their own, and on every rest the
    centre of mass lies over the support polygon."""
    from scipy.spatial import ConvexHull

    from core.gallery_stable import stable_poses

    top = [(x, y, 0.2) for x in (-0.04, 0.06) for y in (-0.03, 0.03)]
    edges = [(x, y, 0.003) for x in (-0.04, 0.06) for y in (-0.03, 0.03)]
    ridge = [(0.008, y, 0.0) for y in (-0.03, 0.03)]
    post = trimesh.convex.convex_hull(np.array(top + edges + ridge))
    transforms, _ = stable_poses(post, post.center_mass)
    downs = np.array([tf[:3, :3].T @ [0, 0, -1] for tf in transforms])
    tilts = sorted(np.degrees(np.arccos(-d[2])) for d in downs if -d[2] > 0.95)
    np.testing.assert_allclose(tilts, np.degrees(np.arctan2([0.003, 0.003], [0.052, 0.048])), atol=0.05)
    for tf in transforms:
        rest = trimesh.transform_points(post.vertices, tf)
        support = rest[rest[:, 2] < 1e-6, :2]
        com_xy = trimesh.transform_points(post.center_mass[None], tf)[0, :2]
        hull = ConvexHull(support)
        assert np.all(hull.equations[:, :2] @ com_xy + hull.equations[:, 2] < -1e-3)  # inside, ≥ 1 mm from edges
