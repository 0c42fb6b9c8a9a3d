"""Result files: float TIFF depth with NaN, confidence TIFF, false-colour PNG, PLY point clouds."""

from __future__ import annotations

import json

import cv2
import numpy as np
import plyfile
import trimesh
import pytest
import tifffile

from processing.eff import edge_from_focus
from processing.export import (colour_bar_ticks, depth_to_points, write_depth_png, write_ply, write_png,
                               write_tiff)
from processing.sff import shape_from_focus


def depth_map():
    yy, xx = np.indices((40, 60))
    depth = (10.0 + 0.5 * xx + 0.25 * yy).astype(np.float32)
    depth[5:9, 7:12] = np.nan
    return depth


def test_depth_tiff_round_trips_float32_with_nan_and_records_the_units(tmp_path):
    depth = depth_map()
    path = write_tiff(tmp_path / "depth.tif", depth, unit="um")
    back = tifffile.imread(path)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, depth)  # NaNs in the same places, values bit-exact
    with tifffile.TiffFile(path) as tif:
        assert tif.is_imagej and tif.imagej_metadata["vunit"] == "um"  # ImageJ's unit of the pixel values
        assert "unit" not in tif.imagej_metadata  # no spacing given: no lateral unit claimed
        assert json.loads(tif.imagej_metadata["Info"]) == {"unit": "um", "px_um": None, "invalid": "NaN"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["depth.tif"]  # no temp file left behind


@pytest.mark.parametrize("px_um", [0.69, 3.45 / 7.0, 0.123456789, 12.5])
def test_tiff_carries_its_pixel_spacing_for_tifffile_and_imagej(tmp_path, px_um):
    path = write_tiff(tmp_path / "depth.tif", depth_map(), unit="um", px_um=px_um)
    # tifffile stores 1/px_um as a rational of two 32-bit integers; for these values the spacing reads back within
    # 2.1e-16 relative (measured: float64 rounding). 1e-14 leaves room for the rational approximation of other
    # values, while a wrong scale or unit (10^4 for centimetres, 10^6 for metres) still fails.
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        assert page.resolutionunit == tifffile.RESUNIT.NONE  # as ImageJ writes µm: the unit is in the description
        x_res, y_res = page.get_resolution()
        assert 1.0 / x_res == pytest.approx(px_um, rel=1e-14) and 1.0 / y_res == pytest.approx(px_um, rel=1e-14)
        meta = tif.imagej_metadata
        assert meta["unit"] == "um" and meta["vunit"] == "um"
        assert json.loads(meta["Info"]) == {"unit": "um", "px_um": px_um, "invalid": "NaN"}
        # ImageJ/Fiji read the calibration from these description lines (ij.io.FileOpener: unit=, vunit=).
        assert "\nunit=um" in page.description and "\nvunit=um" in page.description


def test_tiff_rejects_a_bad_pixel_spacing(tmp_path):
    for bad in (0.0, -1.0, float("nan"), True, "0.69"):
        with pytest.raises(ValueError, match=r"^px_um must be a positive number, got "):
            write_tiff(tmp_path / "x.tif", depth_map(), px_um=bad)
    assert list(tmp_path.iterdir()) == []


def test_confidence_and_all_in_focus_tiffs_keep_their_dtype(tmp_path):
    conf = np.linspace(0, 1, 600, dtype=np.float64).reshape(20, 30)
    aif = np.arange(600, dtype=np.uint16).reshape(20, 30)
    np.testing.assert_array_equal(tifffile.imread(write_tiff(tmp_path / "c.tif", conf)), conf.astype(np.float32))
    np.testing.assert_array_equal(tifffile.imread(write_tiff(tmp_path / "a.tif", aif)), aif)


def test_png_of_an_all_in_focus_image(tmp_path):
    aif = np.linspace(0, 255, 1200, dtype=np.float32).reshape(30, 40)
    back = cv2.imread(str(write_png(tmp_path / "aif.png", aif)), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint8 and back.shape == (30, 40)
    np.testing.assert_array_equal(back, np.rint(aif).astype(np.uint8))
    wide = aif * 100.0  # beyond 8 bit: scaled to the 16-bit range
    back16 = cv2.imread(str(write_png(tmp_path / "wide.png", wide)), cv2.IMREAD_UNCHANGED)
    assert back16.dtype == np.uint16 and back16.max() == 65535 and back16.min() == 0


def test_false_colour_png_has_the_map_a_colour_bar_and_grey_invalid_points(tmp_path):
    depth = depth_map()
    img = cv2.imread(str(write_depth_png(tmp_path / "depth.png", depth, px_um=0.69)))
    assert img.shape[0] > depth.shape[0] and img.shape[1] > depth.shape[1] + 20  # bar and labels around it
    # The map sits inside the canvas with its NaN block drawn mid-grey.
    grey = np.all(img == 128, axis=2)
    assert cv2.erode(grey.view(np.uint8), np.ones((4, 5), np.uint8)).sum() == 1  # exactly one 4x5 grey block
    colours = img[~grey & ~np.all(img == 255, axis=2) & ~np.all(img == 0, axis=2)]
    assert len(np.unique(colours.reshape(-1, 3), axis=0)) > 50  # a colour ramp, not a flat picture


def test_false_colour_png_rejects_a_map_without_valid_points(tmp_path):
    with pytest.raises(ValueError, match="no valid"):
        write_depth_png(tmp_path / "x.png", np.full((10, 10), np.nan), px_um=1.0)
    with pytest.raises(ValueError, match="px_um must be a positive number"):
        write_depth_png(tmp_path / "x.png", depth_map(), px_um=-1.0)
    with pytest.raises(ValueError, match="need vmin_um < vmax_um"):
        write_depth_png(tmp_path / "x.png", depth_map(), px_um=1.0, vmin_um=5.0, vmax_um=5.0)


def test_point_cloud_ply_is_binary_little_endian_with_xyz_in_micrometres_and_no_invalid_points(tmp_path):
    depth = depth_map()
    intensity = np.arange(depth.size, dtype=np.float32).reshape(depth.shape)
    points, inten = depth_to_points(depth, px_um=0.69, intensity=intensity)
    assert points.shape == (np.isfinite(depth).sum(), 3)
    path = write_ply(tmp_path / "cloud.ply", points, inten)
    ply = plyfile.PlyData.read(str(path))
    assert ply.text is False and ply.byte_order == "<"
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    v = ply["vertex"]
    assert [p.name for p in v.properties] == ["x", "y", "z", "intensity", "red", "green", "blue"]
    assert v.count == np.isfinite(depth).sum()
    rows, cols = np.nonzero(np.isfinite(depth))
    np.testing.assert_allclose(v["x"], cols * 0.69, rtol=1e-6)
    np.testing.assert_allclose(v["y"], (depth.shape[0] - 1 - rows) * 0.69, rtol=1e-6)  # y up the image
    np.testing.assert_allclose(v["z"], depth[rows, cols], rtol=1e-6)
    np.testing.assert_array_equal(v["intensity"], intensity[rows, cols])
    assert v["red"].max() == 255 and v["red"].min() == 0


def test_point_cloud_is_right_handed_with_units_and_columns_in_its_header(tmp_path):
    # A plane rising by 0.3 um per pixel towards the image's right and by 0.5 um per pixel towards its top, as the
    # camera sees it (row 0 is the top row). In a right-handed frame with x right and z up, y points up the image,
    # so the fitted plane must rise along +y and the cross product of the x and y axes must point up (+z): with
    # y = row the part is mirrored and the plane falls along y.
    h, w = 20, 30
    rows, cols = np.mgrid[0:h, 0:w]
    depth = (0.3 * cols + 0.5 * (h - 1 - rows)).astype(np.float32)
    path = write_ply(tmp_path / "plane.ply", *depth_to_points(depth, 0.5, np.ones_like(depth)))
    ply = plyfile.PlyData.read(str(path))
    assert any("micrometres (um)" in line for line in ply.comments)
    assert any("right-handed" in line for line in ply.comments)
    assert any(line.startswith("intensity:") and "red green blue" in line for line in ply.comments)
    v = ply["vertex"]
    design = np.column_stack([v["x"], v["y"], np.ones(v.count)])
    slope_x, slope_y, _ = np.linalg.lstsq(design, np.asarray(v["z"], np.float64), rcond=None)[0]
    # per um of x and y: 0.3 / 0.5 and 0.5 / 0.5; float32 coordinates and heights keep about 1e-6 of them.
    assert (slope_x, slope_y) == (pytest.approx(0.6, abs=1e-5), pytest.approx(1.0, abs=1e-5))
    # The point one column right and the point one row up of the bottom-left pixel span the frame's x and y.
    points = np.column_stack([v["x"], v["y"], v["z"]]).reshape(h, w, 3)
    corner = points[h - 1, 0]
    normal = np.cross(points[h - 1, 1] - corner, points[h - 2, 0] - corner)
    assert normal[2] > 0 and normal[2] / np.linalg.norm(normal) > 0.5  # the surface faces the camera (+z)


def test_trimesh_reads_the_point_cloud_as_written(tmp_path):
    # A second, independent PLY reader, as a CAD or point-cloud user would open the file (trimesh; Open3D's wheel
    # is several hundred MB and reads the same header): same points in µm, the colour columns as vertex colours.
    depth = depth_map()
    points, intensity = depth_to_points(depth, px_um=0.69, intensity=np.ones_like(depth))
    path = write_ply(tmp_path / "cloud.ply", points, intensity)
    cloud = trimesh.load(path)
    assert isinstance(cloud, trimesh.PointCloud) and len(cloud.vertices) == np.isfinite(depth).sum()
    np.testing.assert_array_equal(cloud.vertices, points.astype(np.float32))  # float32 in the file, read exactly
    v = plyfile.PlyData.read(str(path))["vertex"]
    np.testing.assert_array_equal(cloud.colors[:, :3], np.column_stack([v["red"], v["green"], v["blue"]]))


def test_colour_bar_ticks_are_round_values_within_the_range():
    # The old labels were the range's quarters: 100.87, 102.64, 104.40, 106.17, 107.93 um.
    assert colour_bar_ticks(100.87, 107.93) == [(102.0, "102 um"), (104.0, "104 um"), (106.0, "106 um")]
    assert colour_bar_ticks(-20.0, 130.0) == [(0.0, "0 um"), (50.0, "50 um"), (100.0, "100 um")]
    assert [label for _, label in colour_bar_ticks(99.5, 100.5)] == ["99.6 um", "99.8 um", "100.0 um", "100.2 um",
                                                                      "100.4 um"]
    assert colour_bar_ticks(0.0, 0.07)[-1] == (0.06, "0.06 um")
    for lo, hi in [(-3.3, 71.9), (1e-3, 2.2e-3), (512.0, 4096.0)]:
        values = [value for value, _ in colour_bar_ticks(lo, hi)]
        assert 2 <= len(values) <= 7 and lo <= values[0] and values[-1] <= hi
    with pytest.raises(ValueError, match="need finite vmin_um < vmax_um"):
        colour_bar_ticks(5.0, 5.0)


def test_ply_rejects_bad_points(tmp_path):
    with pytest.raises(ValueError, match=r"points_um must be \(N, 3\)"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 2)))
    with pytest.raises(ValueError, match="NaN or infinite"):
        write_ply(tmp_path / "x.ply", np.full((4, 3), np.nan))
    with pytest.raises(ValueError, match=r"intensity must be \(4,\)"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 3)), np.zeros(3))
    assert list(tmp_path.iterdir()) == []


def test_dense_and_edge_results_export_end_to_end(tmp_path):
    rng = np.random.default_rng(0)
    z = np.arange(8) * 2.0
    base = cv2.GaussianBlur(rng.random((48, 48)).astype(np.float32), (0, 0), 1.0) * 200 + 20
    stack = np.stack([cv2.GaussianBlur(base, (0, 0), 0.5 + 0.4 * abs(zk - 7.0)) for zk in z]).astype(np.uint8)
    dense = shape_from_focus(stack, z)
    edges = edge_from_focus(stack, z)
    write_tiff(tmp_path / "depth.tif", dense.depth_um, unit="um")
    write_tiff(tmp_path / "confidence.tif", dense.confidence)
    write_png(tmp_path / "aif.png", dense.all_in_focus)
    write_depth_png(tmp_path / "depth.png", dense.depth_um, px_um=0.69)
    write_ply(tmp_path / "dense.ply", *depth_to_points(dense.depth_um, 0.69, dense.all_in_focus))
    write_ply(tmp_path / "edges.ply", *depth_to_points(edges.depth_um, 0.69, edges.mean_image))
    assert plyfile.PlyData.read(str(tmp_path / "edges.ply"))["vertex"].count == edges.z_um.size
    assert plyfile.PlyData.read(str(tmp_path / "dense.ply"))["vertex"].count == dense.valid.sum()
