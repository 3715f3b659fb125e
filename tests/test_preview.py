"""PNG previews written by fit_asset: files, sizes, content, and the severity colours."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from worker.core.synthetic import make_humanoid
from worker.pipeline import preview
from worker.pipeline.fit import FitRequest, fit_asset
from worker.usd.skel import write_rig

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def shrunk(tmp_path_factory: pytest.TempPathFactory):
    """The synthetic humanoid fitted with its LeftArm capsule at half the radius."""
    folder = tmp_path_factory.mktemp("shrunk")
    source = folder / "synth.usda"
    write_rig(make_humanoid(frames=30).rig, source)
    (folder / "synth.capfit.yaml").write_text(
        "schema_version: 1\nparts:\n  LeftArm: {radius_scale: 0.5}\n")
    out = folder / "out" / "synth"
    return out, fit_asset(FitRequest(input_path=source, output_dir=out))


def _image(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    with Image.open(path) as img:
        img.verify()
    with Image.open(path) as img:
        assert img.mode == "RGB"
        return np.asarray(img.convert("RGB")).astype(np.int64)


def test_preview_files_exist_and_are_listed(shrunk) -> None:
    out, result = shrunk
    report = json.loads((out / "report.json").read_text())
    listed = report["outputs"]["previews"]
    assert set(listed) == {"front", "side", "frames"}
    for key, name in preview.FILES.items():
        assert listed[key] == str(out / name)
        assert (out / name).is_file()
    assert "preview_s" in report["timings"]
    assert result.qa is not None


def test_previews_have_the_expected_size_and_are_not_blank(shrunk) -> None:
    out, _ = shrunk
    for view in ("front", "side"):
        pixels = _image(out / preview.FILES[view])
        assert pixels.shape == (preview.PREVIEW_SIZE[1], preview.PREVIEW_SIZE[0], 3)
        assert pixels.std() > 20
        # The mesh covers a good part of the picture area, not a dot nor everything.
        body = pixels[preview.HEADER:-preview.FOOTER]
        not_background = (np.abs(body - np.array(preview.BACKGROUND)).sum(axis=2) > 30).mean()
        assert 0.05 < not_background < 0.9, view
    sheet = _image(out / preview.FILES["frames"])
    width, height = preview.sheet_size(1)
    assert sheet.shape == (height, width, 3)
    # Each of the four tiles shows something, and the frames differ (the body moves).
    tiles = [sheet[preview.HEADER + 20:, c * preview.TILE_SIZE[0]:(c + 1) * preview.TILE_SIZE[0]]
             for c in range(preview.SHEET_COLUMNS)]
    assert all(t.std() > 20 for t in tiles)
    assert np.abs(tiles[0] - tiles[1]).mean() > 1


def _near(pixels: np.ndarray, xy: np.ndarray, radius: int = 3) -> np.ndarray:
    x, y = (round(float(v)) for v in xy)
    return pixels[y - radius:y + radius + 1, x - radius:x + radius + 1].reshape(-1, 3)


def _colour_distance(window: np.ndarray, colour: tuple[int, int, int]) -> float:
    return float(np.linalg.norm(window - np.array(colour), axis=1).min())


def test_shrunk_collider_is_drawn_in_the_warning_colour(shrunk) -> None:
    out, result = shrunk
    severities = result.qa.severities
    assert severities["LeftArm"] == "warning"
    assert severities["LeftElbow"] == "ok"
    fits = {f.part: f for f in result.fits}
    pixels = _image(out / preview.FILES["front"])
    camera = preview.view_camera(result.rig, result.fits, "front")
    for part, expected, other in (("LeftArm", "warning", "ok"), ("LeftElbow", "ok", "warning")):
        fit = fits[part]
        centre = fit.bind_transform[:3, 3]
        # The outline crosses the shaft's middle one radius off the axis (perpendicular to the
        # arm, i.e. along the up axis of this view).
        edge = camera.project(centre + np.array([0.0, fit.radius, 0.0]))
        window = _near(pixels, edge)
        assert _colour_distance(window, preview.COLOURS[expected]) < 40, part
        assert _colour_distance(window, preview.COLOURS[other]) > 60, part
    # The translucent fill tints the middle of the capsule: amber has far more red than blue.
    r, g, b = _near(pixels, camera.project(fits["LeftArm"].bind_transform[:3, 3]), 1).mean(axis=0)
    assert r > b + 40 and r >= g


def test_error_collider_is_drawn_red(tmp_path: Path) -> None:
    rig = make_humanoid(frames=0).rig
    from worker.core.fitting import fit_rig
    from worker.pipeline.fit import resolve_parts

    parts, _, _ = resolve_parts(rig, FitRequest(Path("x.usda"), tmp_path))
    fits, _ = fit_rig(rig, parts)
    image = preview.render_view(rig, fits, {"RightKnee": "error"}, "front", "t")
    pixels = np.asarray(image.convert("RGB")).astype(np.int64)
    knee = next(f for f in fits if f.part == "RightKnee")
    camera = preview.view_camera(rig, fits, "front")
    edge = camera.project(knee.bind_transform[:3, 3] + np.array([knee.radius, 0.0, 0.0]))
    assert _colour_distance(_near(pixels, edge), preview.COLOURS["error"]) < 40
    assert image.size == preview.PREVIEW_SIZE


def test_footer_strip_of_one_view_is_the_others(tmp_path: Path) -> None:
    rig = make_humanoid(frames=0).rig
    from worker.core.fitting import fit_rig
    from worker.pipeline.fit import resolve_parts

    parts, _, _ = resolve_parts(rig, FitRequest(Path("x.usda"), tmp_path))
    fits, _ = fit_rig(rig, parts)
    severities = {"RightKnee": "error", "LeftArm": "warning"}
    codes = {"RightKnee": ["QA_SELF_OVERLAP"], "LeftArm": ["CAPSULE_SHRUNK"]}
    front = preview.render_view(rig, fits, severities, "front", "t", codes)
    side = preview.render_view(rig, fits, severities, "side", "t", codes)
    pasted = preview.render_view(rig, fits, severities, "side", "t", codes,
                                 footer=preview._footer_strip(front))
    assert (np.asarray(pasted) == np.asarray(side)).all()
    assert (np.asarray(side)[-preview.FOOTER:] != 255).any()  # the footer lists the parts


def test_no_animation_no_contact_sheet(tmp_path: Path) -> None:
    source = tmp_path / "still.usda"
    write_rig(make_humanoid(frames=0).rig, source)
    out = tmp_path / "out" / "still"
    result = fit_asset(FitRequest(input_path=source, output_dir=out))
    assert set(result.report.outputs.previews) == {"front", "side"}
    assert not (out / preview.FILES["frames"]).exists()
    off = fit_asset(FitRequest(input_path=source, output_dir=tmp_path / "off", previews=False))
    assert off.report.outputs.previews == {}
    assert not list((tmp_path / "off").glob("*.png"))


def test_rasterizer_covers_triangles_and_keeps_the_nearest(tmp_path: Path) -> None:
    view = preview.views("Y")["front"]
    camera = preview.Camera(view, scale=10.0, cx=50.0, cy=50.0, mid_u=0.0, mid_v=0.0)
    # A 4 x 4 square (two triangles) in the z = 0 plane: 40 x 40 pixels at scale 10.
    square = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], dtype=float)
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    rgb, covered = preview.rasterize(camera, square, tris, (100, 100))
    assert covered.sum() == 40 * 40
    assert covered[50, 50] and not covered[5, 5]
    # A second, tilted (so differently shaded) triangle in front of the square's centre.
    front = np.array([[-1, -1, 1], [1, -1, 2], [0, 1, 1]], dtype=float)
    both = np.concatenate([square, front])
    rgb2, _ = preview.rasterize(camera, both, np.concatenate([tris, [[4, 5, 6]]]), (100, 100))
    assert (rgb2[50, 50] != rgb[50, 50]).any()  # the nearer triangle wins at the centre
    assert (rgb2[15, 15] == rgb[15, 15]).all()  # and only where it covers the square
    # The same tilted triangle *behind* the square is hidden.
    behind = both.copy()
    behind[4:, 2] -= 5
    rgb3, _ = preview.rasterize(camera, behind, np.concatenate([tris, [[4, 5, 6]]]), (100, 100))
    assert (rgb3 == rgb).all()
    # Corner indices as numpy indexing takes them (the gathers skip the bounds checks): a
    # negative one counts from the end, one past the end raises.
    wrapped, _ = preview.rasterize(camera, square, np.array([[0, 1, -2], [0, -2, 3]]), (100, 100))
    assert (wrapped == rgb).all()
    with pytest.raises(IndexError):
        preview.rasterize(camera, square, np.array([[0, 1, 4]]), (100, 100))


def test_stadium_outline_is_at_the_radius() -> None:
    a, b = np.array([10.0, 10.0]), np.array([30.0, 20.0])
    poly = np.array(preview.stadium(a, b, 5.0))
    d = b - a
    t = np.clip(((poly - a) @ d) / (d @ d), 0, 1)
    dist = np.linalg.norm(poly - (a + t[:, None] * d), axis=1)
    assert np.allclose(dist, 5.0)
    circle = np.array(preview.stadium(a, a, 3.0))
    assert np.allclose(np.linalg.norm(circle - a, axis=1), 3.0)
    # All capsules at once: the same points, a sphere's circle too.
    batch = preview._stadium_outlines(np.stack([a, a]), np.stack([b, a]), np.array([5.0, 3.0]))
    assert (batch[0] == poly.ravel()).all() and (batch[1] == circle.ravel()).all()


def test_remembered_text_measures_are_pillows() -> None:
    from PIL import ImageDraw

    draw = ImageDraw.Draw(Image.new("RGB", (1, 1)), "RGBA")
    font = preview._font(13 * preview._SUPERSAMPLE)
    for text in ("RightShoulder", "Head"):
        assert preview._text_length(font, text) == draw.textlength(text, font=font)
        for x, y in ((228.94010315576895, 229.0073074861631), (8.5528628149503, 1093.59043766)):
            box = preview._text_box(font, text, preview._LABEL_STROKE)
            assert (box[0] + x, box[1] + y, box[2] + x, box[3] + y) == draw.textbbox(
                (x, y), text, font=font, stroke_width=preview._LABEL_STROKE)


def test_png_writer_round_trips_the_pixels(tmp_path: Path, monkeypatch) -> None:
    rng = np.random.default_rng(3)
    pixels = rng.integers(0, 256, size=(150, 53, 3), dtype=np.uint8)
    pixels[10:20] = preview.BACKGROUND  # flat runs as well as noise
    path = tmp_path / "x.png"
    preview.save_png(Image.fromarray(pixels, "RGB"), path)
    assert (_image(path) == pixels).all()
    with Image.open(path) as img:
        assert img.size == (53, 150)
    # Rows fed to the deflate stream a few at a time (the last piece shorter): the same
    # IDAT as one buffer of all rows, whatever the piece.
    rows = np.zeros((150, 3 * 53 + 1), dtype=np.uint8)
    rows[:, 1:] = pixels.reshape(150, -1)
    assert zlib.compress(rows.tobytes(), 1) in path.read_bytes()
    assert preview._PNG_ROWS < 150 and 150 % preview._PNG_ROWS
    monkeypatch.setattr(preview, "_PNG_ROWS", 7)
    preview.save_png(Image.fromarray(pixels, "RGB"), tmp_path / "y.png")
    assert (tmp_path / "y.png").read_bytes() == path.read_bytes()


def _humanoid_view():
    from worker.core.fitting import fit_rig
    from worker.pipeline.fit import resolve_parts

    rig = make_humanoid(frames=0, sides=24, ring_factor=3).rig
    parts, _, _ = resolve_parts(rig, FitRequest(Path("x.usda"), Path("out")))
    fits, _ = fit_rig(rig, parts)
    scene = preview._scene(rig)
    return rig, fits, scene, preview.view_camera(rig, fits, "front", scene.points)


def test_chunked_scan_and_stacked_images_give_the_same_pixels(monkeypatch) -> None:
    _, _, scene, camera = _humanoid_view()
    rgb, covered = preview.rasterize(camera, scene.points, scene.tris, preview.PREVIEW_SIZE)
    assert covered.sum() > 10_000
    # Chunks of a few triangles and batches of a few pixels: the same z-buffer.
    monkeypatch.setattr(preview, "_CHUNK", 7)
    monkeypatch.setattr(preview, "_MAX_CANDIDATES", 50)
    rgb_small, covered_small = preview.rasterize(camera, scene.points, scene.tris,
                                                 preview.PREVIEW_SIZE)
    assert (covered_small == covered).all() and (rgb_small == rgb).all()
    monkeypatch.undo()
    # The same mesh in the second of two stacked images (the contact sheet's single pass),
    # a shifted copy in the first: the second image is the picture drawn alone.
    pts = np.asarray(scene.points, dtype=np.float64)
    xy = camera.project(pts)
    n = len(pts)
    x = np.concatenate([xy[:, 0] + 40, xy[:, 0]])
    y = np.concatenate([xy[:, 1], xy[:, 1]])
    z = np.concatenate([camera.depth(pts), camera.depth(pts)])
    hits = preview._zbuffer(x, y, z, scene.tris, preview.PREVIEW_SIZE, 2, n)
    stack = preview._canvas(preview.PREVIEW_SIZE, 2)
    preview._paint(stack, hits, camera.scale)
    assert (preview._as_rgb(stack[1]) == rgb).all()
    assert (preview._as_rgb(stack[0]) != rgb).any()
    # Rows of the copies: copy k of triangle i is row k * t + i; chunks do not matter.
    assert hits.live.max() >= len(scene.tris) > hits.live.min()
    monkeypatch.setattr(preview, "_CHUNK", 7)
    small = preview._zbuffer(x, y, z, scene.tris, preview.PREVIEW_SIZE, 2, n)
    for field in ("pixels", "nearest", "live", "dzdx", "dzdy"):
        assert (getattr(small, field) == getattr(hits, field)).all(), field
    # The z-buffer memory kept for the next call is empty again.
    assert (preview._MEMORY.zbuf == preview._NONE).all()


def test_supersampling_only_the_capsules_box_changes_nothing() -> None:
    _, fits, scene, camera = _humanoid_view()
    canvas, _ = preview._render(camera, scene.points, scene.tris, preview.PREVIEW_SIZE)
    start, end, radii = preview._capsule_geometry(fits)
    severities = ["error" if f.part == "LeftArm" else "ok" for f in fits]
    overlay = preview._overlay(camera, start, end, radii, severities, [f.part for f in fits],
                               preview.PREVIEW_SIZE)
    width, height = preview.PREVIEW_SIZE
    assert overlay.texts  # the flagged capsule is labelled
    box = overlay.box
    assert 0 < box[0] and box[2] < width * 2  # the box is smaller than the picture
    cropped = preview._image(canvas[0])
    preview._compose(cropped, overlay)
    whole = preview._image(canvas[0])
    overlay.box = (-10.0, -10.0, width * 2 + 10.0, height * 2 + 10.0)
    preview._compose(whole, overlay)
    a, b = np.asarray(cropped), np.asarray(whole)
    assert (a == b).all()
    assert (a != preview._as_rgb(canvas[0])).any(axis=2).sum() > 1000  # capsules drawn


def test_decimate_groups_by_cube_with_the_lowest_vertex_as_representative() -> None:
    rig = make_humanoid(frames=0, sides=24, ring_factor=3).rig
    scene = preview._scene(rig)
    # One vertex no triangle uses (it must not represent its cube).
    spare = len(scene.points)
    points = np.concatenate([scene.points[:1] + 1e-4, scene.points])
    tris = scene.tris + 1
    cell = 0.02
    got = preview.decimate(preview._Scene(points, tris), cell)
    assert got.vertices is not None and len(got.points) < 0.7 * spare
    # Reference: np.unique over the used vertices' cubes.
    from worker.core.geometry import column_range

    lo = column_range(points)[0]
    cells = np.floor((points - lo) / cell).astype(np.int64)
    used = np.unique(tris)
    cubes = [tuple(c) for c in cells[used]]
    order = sorted(set(cubes))
    rank = {c: i for i, c in enumerate(order)}
    first: dict[tuple[int, ...], int] = {}
    for v, c in zip(used.tolist(), cubes, strict=True):
        first.setdefault(c, v)
    assert got.vertices.tolist() == [first[c] for c in order]
    assert 0 not in got.vertices.tolist()
    group = np.zeros(len(points), dtype=np.int64)
    group[used] = [rank[c] for c in cubes]
    expected = group[tris]
    keep = (expected[:, 0] != expected[:, 1]) & (expected[:, 1] != expected[:, 2]) & (
        expected[:, 2] != expected[:, 0])
    assert (got.tris == expected[keep]).all()
    assert np.allclose(got.points, lo + (cells[got.vertices] + 0.5) * cell)


def test_sheet_draws_each_pose_once_and_every_tile_as_before(tmp_path: Path,
                                                            monkeypatch) -> None:
    """A still clip's tiles are one pose: drawn once, pasted into each tile; the sheet is the
    one drawn tile by tile (each pose its own) but for float32 rounding of the skinning."""
    from tests.rigs import humanoid_with_clips
    from worker.core.fitting import FitOptions
    from worker.core.precision import stored_animations
    from worker.pipeline.fit import fit_parts_of, resolve_parts

    rig = humanoid_with_clips(["Take 001", "Wave"])
    parts, _, _ = resolve_parts(rig, FitRequest(input_path=tmp_path / "x.glb",
                                                output_dir=tmp_path / "out"))
    fits, _ = fit_parts_of(rig, parts, FitOptions())
    stored = stored_animations(rig)
    skinned: list[int] = []
    real_skin = preview.BlendMatrix.skin

    def counted(self, skinning):
        skinned.append(len(skinning))
        return real_skin(self, skinning)

    monkeypatch.setattr(preview.BlendMatrix, "skin", counted)
    once = np.asarray(preview.render_sheet(rig, fits, {}, "synth", None, stored))
    # The still clip holds the wave's first pose: its whole row and the wave's first tile are
    # one pose, the wave's other tiles one each.
    assert skinned == [preview.SHEET_COLUMNS]
    monkeypatch.setattr(preview.tf, "distinct_poses",
                        lambda world: (np.arange(len(world)), np.arange(len(world))))
    each = np.asarray(preview.render_sheet(rig, fits, {}, "synth", None, stored))
    assert skinned[1] == 2 * preview.SHEET_COLUMNS
    assert once.shape == each.shape
    differ = np.count_nonzero((once != each).any(axis=2))
    assert differ <= 0.001 * once.shape[0] * once.shape[1], differ
    tw, th = preview.TILE_SIZE
    row = once[preview.HEADER + 20:preview.HEADER + th]  # below the labels
    tiles = [row[:, c * tw:(c + 1) * tw] for c in range(preview.SHEET_COLUMNS)]
    assert all((tile == tiles[0]).all() for tile in tiles[1:])  # the still clip's row
    assert tiles[0].std() > 5  # a character, not an empty tile
