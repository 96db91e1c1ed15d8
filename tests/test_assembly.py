import json
import warnings

import numpy as np
import pytest
import trimesh

from assemblyopt.assembly import AssemblyWarning, load_assembly, unit_scale
from assemblyopt.bundled import bundled_meshes, bundled_names, write_bundled
from assemblyopt.errors import (
    AssemblyNotFound,
    ConfigError,
    MeshReadError,
    NoMeshesFound,
    NonWatertightMesh,
    PartNotFound,
    PartsInterpenetrate,
    UnknownBundledAssembly,
)
from tests.conftest import shared_assembly_dir


def _write(folder, meshes):
    folder.mkdir(parents=True, exist_ok=True)
    for name, mesh in meshes.items():
        mesh.export(folder / f"{name}.stl")
    return folder


def _box(size, center):
    return trimesh.creation.box(
        extents=size, transform=trimesh.transformations.translation_matrix(center)
    )


# --- bundled assemblies ------------------------------------------------------------------


def test_bundled_peg_beam_parts_and_contacts(peg_beam):
    assert peg_beam.part_ids == ["beam", "peg_left", "peg_right", "post_left", "post_right"]
    pairs = set(peg_beam.contacts.pairs())
    assert pairs == {
        ("beam", "peg_left"),
        ("beam", "peg_right"),
        ("beam", "post_left"),
        ("beam", "post_right"),
        ("peg_left", "post_left"),
        ("peg_right", "post_right"),
    }
    # the beam rests on the posts: normals from beam into post point down
    c = peg_beam.contacts.between("beam", "post_left")
    # (points on the coinciding hole rims get the 45° edge pseudonormal)
    assert np.mean(c.normals[:, 2] < -0.99) > 0.6
    assert np.all(c.normals[:, 2] < -0.7)
    assert np.allclose(c.points_m[:, 2].mean(), 0.040, atol=1e-3)
    # seen from the post the normals flip
    assert np.allclose(peg_beam.contacts.between("post_left", "beam").normals, -c.normals)


def test_bundled_shelf_frame_has_seven_parts_connected(shelf_frame):
    assert len(shelf_frame) == 7
    assert shelf_frame.contacts.is_connected(shelf_frame.part_ids)
    assert set(shelf_frame.contacts.neighbours("shelf")) == {
        "pin_left",
        "pin_right",
        "upright_left",
        "upright_right",
    }
    # the pins go in sideways: their shaft contacts have horizontal normals
    c = shelf_frame.contacts.between("pin_left", "shelf")
    assert np.mean(np.abs(c.normals[:, 2]) < 0.99) > 0.5
    assert not shelf_frame.contacts.is_connected(["top", "shelf"])


def test_contact_points_lie_on_both_parts(shelf_frame):
    """Independent check with trimesh's ray-based signed distance."""
    for (a, b), c in shelf_frame.contacts.contacts.items():
        for pid in (a, b):
            q = trimesh.proximity.ProximityQuery(shelf_frame.part(pid).mesh)
            d = np.abs(q.signed_distance(c.points_m))
            assert d.max() <= shelf_frame.contact_eps_m + 1e-6, (a, b, pid)


def test_bundled_meshes_are_watertight_and_round_trip(tmp_path):
    for name in bundled_names():
        meshes = bundled_meshes(name)
        assert all(m.is_watertight and m.volume > 0 for m in meshes.values())
    write_bundled("peg_beam", tmp_path / "pb")
    again = load_assembly(tmp_path / "pb")
    direct = load_assembly("bundled:peg_beam")
    assert again.part_ids == direct.part_ids
    assert set(again.contacts.pairs()) == set(direct.contacts.pairs())
    for pid in direct.part_ids:
        assert again.part(pid).mass.mass_kg == pytest.approx(
            direct.part(pid).mass.mass_kg, rel=1e-6
        )


def test_unknown_bundled_name_lists_valid_ones():
    with pytest.raises(UnknownBundledAssembly, match="peg_beam"):
        load_assembly("bundled:nope")


def test_unknown_part_lists_valid_ids(peg_beam):
    with pytest.raises(PartNotFound, match="post_left"):
        peg_beam.part("post_middle")


# --- mass properties and units -----------------------------------------------------------


def test_mass_properties_of_a_box_match_the_formula(tmp_path):
    a, b, c = 0.02, 0.03, 0.04
    folder = _write(tmp_path / "box", {"block": _box((a, b, c), (0.0, 0.0, c / 2))})
    asm = load_assembly(folder, density_kg_m3=1000.0)
    m = asm.part("block").mass
    assert m.mass_kg == pytest.approx(1000.0 * a * b * c, rel=1e-6)
    assert np.allclose(m.com_m, [0, 0, c / 2], atol=1e-12)
    expected = m.mass_kg / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    assert np.allclose(m.inertia_kg_m2, expected, rtol=1e-6, atol=1e-15)  # STL is float32


def test_units_and_config_contact_eps(tmp_path):
    folder = _write(
        tmp_path / "cm",
        {"a": _box((2.0, 2.0, 2.0), (0, 0, 1.0)), "b": _box((2.0, 2.0, 2.0), (0, 0, 3.15))},
    )
    # 1.5 mm gap: no contact with the default 1 mm ...
    assert load_assembly(folder, units="cm").contacts.pairs() == []
    # ... a contact once config.json says 0.2 cm
    (folder / "config.json").write_text(json.dumps({"contact_eps": 0.2}))
    asm = load_assembly(folder, units="cm")
    assert asm.contact_eps_m == pytest.approx(0.002)
    assert asm.contacts.pairs() == [("a", "b")]
    assert asm.contacts.between("a", "b").distance_m == pytest.approx(0.0015, abs=1e-6)
    assert asm.extent_m == pytest.approx([0.02, 0.02, 0.0415])
    assert unit_scale("mm") == 0.001
    with pytest.raises(ConfigError, match="unknown units"):
        unit_scale("furlong")


def test_absurd_scale_warns_and_suggests_units(tmp_path):
    folder = _write(tmp_path / "big", {"a": _box((20.0, 20.0, 20.0), (0, 0, 10.0))})
    with pytest.warns(AssemblyWarning, match="units='cm'"):
        asm = load_assembly(folder)
    assert asm.warnings


# --- bad input ---------------------------------------------------------------------------


def test_missing_and_empty_folders(tmp_path):
    with pytest.raises(AssemblyNotFound, match="does not exist"):
        load_assembly(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no meshes here")
    with pytest.raises(NoMeshesFound, match="no mesh files"):
        load_assembly(tmp_path / "empty")


def test_broken_obj_names_the_file(tmp_path):
    folder = tmp_path / "broken"
    _write(folder, {"good": _box((0.02, 0.02, 0.02), (0, 0, 0.01))})
    (folder / "bad.obj").write_text("this is not an obj file\nf 1 2 three\n")
    with pytest.raises(MeshReadError, match=r"bad\.obj"):
        load_assembly(folder)


def test_overlapping_parts_name_the_pair_and_depth(tmp_path):
    folder = _write(
        tmp_path / "overlap",
        {
            "left": _box((0.02, 0.02, 0.02), (0, 0, 0.01)),
            "right": _box((0.02, 0.02, 0.02), (0.015, 0, 0.01)),
        },
    )
    with pytest.raises(PartsInterpenetrate) as info:
        load_assembly(folder)
    assert info.value.pair == ("left", "right")
    assert info.value.depth_m == pytest.approx(0.005, abs=5e-4)
    assert "5.0" in str(info.value) or "4.9" in str(info.value)
    # a tolerance above the depth accepts it
    asm = load_assembly(folder, max_penetration_m=0.01)
    assert asm.contacts.between("left", "right").penetration_m == pytest.approx(0.005, abs=5e-4)


@pytest.mark.parametrize(
    ("meshes", "depth_m"),
    [
        # same-size boxes half into each other: their side faces are coplanar, no surfaces face
        ({"a": ((0.02, 0.02, 0.02), (0, 0, 0.01)), "b": ((0.02, 0.02, 0.02), (0, 0, 0.02))}, 0.01),
        # a thin plate sunk 15 mm into a block: none of its faces faces the block's
        (
            {
                "block": ((0.04, 0.04, 0.02), (0, 0, 0.01)),
                "plate": ((0.03, 0.002, 0.03), (0, 0, 0.02)),
            },
            0.01,
        ),
    ],
)
def test_deep_overlaps_without_facing_surfaces_are_reported(tmp_path, meshes, depth_m):
    """The overlap depth is measured by signed distance, not from the contact samples (which
    need facing surfaces and find none here)."""
    folder = _write(tmp_path / "deep", {k: _box(*v) for k, v in meshes.items()})
    with pytest.raises(PartsInterpenetrate) as info:
        load_assembly(folder)
    assert info.value.pair == tuple(sorted(meshes))
    assert info.value.depth_m == pytest.approx(depth_m, abs=1e-3)


def test_shallow_cad_overlap_still_loads(tmp_path):
    """0.1 mm, as CAD exports often have: within the default 1 mm, reported as penetration."""
    folder = _write(
        tmp_path / "shallow",
        {
            "a": _box((0.02, 0.02, 0.02), (0, 0, 0.01)),
            "b": _box((0.02, 0.02, 0.02), (0, 0, 0.0299)),
        },
    )
    asm = load_assembly(folder)
    assert asm.contacts.between("a", "b").penetration_m == pytest.approx(1e-4, abs=2e-5)


def test_open_mesh_is_repaired_with_a_warning(tmp_path):
    box = _box((0.02, 0.02, 0.02), (0, 0, 0.01))
    box.update_faces(np.arange(len(box.faces)) != 0)  # drop one triangle
    box.remove_unreferenced_vertices()
    assert not box.is_watertight
    folder = _write(tmp_path / "open", {"lid": box})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        asm = load_assembly(folder)
    assert any("repaired" in str(w.message) for w in caught)
    assert asm.part("lid").mesh.is_watertight


def test_unrepairable_mesh_raises(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    keep = sphere.triangles_center[:, 2] < 0.012  # cut off a cap: a large hole
    sphere.update_faces(keep)
    sphere.remove_unreferenced_vertices()
    folder = _write(tmp_path / "cup", {"cup": sphere})
    with pytest.raises(NonWatertightMesh, match="cup"):
        load_assembly(folder)


# --- shared benchmark --------------------------------------------------------------------


@pytest.mark.shared
def test_fabrica_car_inspection_figures():
    asm = load_assembly(shared_assembly_dir("car"), units="cm")
    assert len(asm) == 6
    assert asm.extent_m * 1e3 == pytest.approx([171.0, 80.0, 112.0], abs=1.0)
    assert asm.contact_eps_m == pytest.approx(0.002)
    assert set(asm.contacts.pairs()) == {("0", "1"), ("1", "2"), ("1", "3"), ("1", "4"), ("1", "5")}


@pytest.mark.shared
@pytest.mark.parametrize("name", ["beam", "plumbers_block", "cooling_manifold"])
def test_fabrica_assemblies_load_connected(name):
    asm = load_assembly(shared_assembly_dir(name), units="cm")
    assert asm.contacts.is_connected(asm.part_ids)
    assert all(c.penetration_m <= asm.contact_eps_m for c in asm.contacts.contacts.values())


def test_sdf_on_split_triangles_equals_the_original():
    """MeshSDF(max_edge_m) searches split triangles but signs with the original mesh's
    features: the same distances, signs and normals, near and far, as without."""
    from assemblyopt.sdf import MeshSDF

    slab = trimesh.creation.box((0.3, 0.2, 0.02))  # long flat faces: two triangles each
    pocket = trimesh.creation.box((0.05, 0.05, 0.02))
    pocket.apply_translation((0.05, 0.0, 0.012))
    mesh = slab.difference(pocket)
    rng = np.random.default_rng(3)
    surface, _ = trimesh.sample.sample_surface(mesh, 2000, seed=4)
    P = np.vstack(
        [
            rng.uniform(mesh.bounds[0] - 0.01, mesh.bounds[1] + 0.01, (2000, 3)),
            surface + rng.normal(0.0, 3e-4, surface.shape),
            mesh.vertices + rng.normal(0.0, 2e-4, mesh.vertices.shape),
        ]
    )
    a, b = MeshSDF(mesh, max_edge_m=np.inf), MeshSDF(mesh, max_edge_m=0.01)
    assert len(a._tree_F) == len(a.F) and len(b._tree_F) > 10 * len(a.F)
    auto = MeshSDF(mesh)  # its own split (the long slivers)
    assert len(a.F) <= len(auto._tree_F) <= 3 * len(a.F)
    da, db = a.query_features(P), b.query_features(P)
    for d in (db, auto.query_features(P)):
        assert np.allclose(da[0], d[0], atol=1e-12)
        assert np.array_equal(np.sign(da[0]), np.sign(d[0]))
        assert np.allclose(da[2], d[2], atol=1e-9)
    # and against trimesh's own inside test
    inside = mesh.contains(P[:2000])
    assert np.array_equal(inside, db[0][:2000] < 0)


def test_sdf_splits_a_threaded_blocks_slivers_and_keeps_its_distances():
    """The bundled bolt_block's block: the fan of long triangles from its threaded hole to
    its corners is split for the tree (at most 3x the faces); near the thread and far
    from it, the same signed distances and normals as the unsplit tree."""
    from assemblyopt.sdf import MeshSDF

    mesh = load_assembly("bundled:bolt_block").part("block").mesh
    plain, split = MeshSDF(mesh, max_edge_m=np.inf), MeshSDF(mesh)
    assert 1.2 * len(mesh.faces) < len(split._tree_F) <= 3 * len(mesh.faces)
    rng = np.random.default_rng(0)
    surface, _ = trimesh.sample.sample_surface(mesh, 3000, seed=1)
    P = np.vstack(
        [
            surface + rng.normal(0.0, 2e-4, surface.shape),
            rng.uniform(mesh.bounds[0] - 0.005, mesh.bounds[1] + 0.005, (3000, 3)),
        ]
    )
    d0, d1 = plain.query_features(P), split.query_features(P)
    assert np.allclose(d0[0], d1[0], atol=1e-12)
    assert np.array_equal(np.sign(d0[0]), np.sign(d1[0]))
    assert np.allclose(d0[2], d1[2], atol=1e-9)
