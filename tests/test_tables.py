import pytest

from debris_twin.errors import InputError
from debris_twin.io.tables import FIXED_CLASS_NAMES, load_categories, load_classes

BUILT_IN = load_classes()


def test_built_in_classes_have_the_fixed_ids_and_documented_densities():
    assert {c.id: c.name for c in BUILT_IN.classes} == FIXED_CLASS_NAMES
    densities = {c.name: c.bulk_density_kg_m3 for c in BUILT_IN.debris}
    assert densities == {"metal_girder": 900, "portable_toilet": 30, "pvc_pipe": 256, "plywood": 550,
                         "metal_pipe": 1380}  # fmt: skip
    assert {c.name: c.shape for c in BUILT_IN.debris}["plywood"] == "sheet"
    assert BUILT_IN.color_lut()[4].tolist() == list(BUILT_IN[4].rgb)


def test_saffir_simpson_lower_bounds():
    assert [(c.number, c.lower_mps) for c in load_categories()] == [(1, 33.1), (2, 42.9), (3, 49.6), (4, 58.1),
                                                                    (5, 70.2)]  # fmt: skip


def _table(tmp_path, body):
    path = tmp_path / "classes.toml"
    path.write_text('[[class]]\nid = 0\nname = "background"\ncolor = "#808080"\n' + body)
    return path


GOOD = ('[[class]]\nid = 4\nname = "plywood"\ncolor = "#E69F00"\nbulk_density_kg_m3 = 600\nshape = "sheet"\n'
        "unit_length_m = 2.4\nunit_width_m = 1.2\nunit_height_m = 0.012\nforce_coefficient = 0.9\n")  # fmt: skip


def test_user_table_overrides_values(tmp_path):
    table = load_classes(_table(tmp_path, GOOD))
    assert table[4].bulk_density_kg_m3 == 600
    assert table[4].restraint_factor == 1.0  # default
    assert [c.id for c in table.classes] == [0, 4]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (("bulk_density_kg_m3 = 600", "bulk_density_kg_m3 = -1"), "key 'bulk_density_kg_m3' must be > 0"),
        (("bulk_density_kg_m3 = 600\n", ""), "missing key 'bulk_density_kg_m3'"),
        (('shape = "sheet"', 'shape = "blob"'), "key 'shape' must be one of"),
        (('name = "plywood"', 'name = "timber"'), "id 4 is fixed as 'plywood'"),
        (('color = "#E69F00"', 'color = "orange"'), "key 'color'"),
        (("id = 4", "id = 300"), "key 'id' must be an integer 0..255"),
        (("unit_width_m = 1.2", 'unit_width_m = "wide"'), "key 'unit_width_m' must be a number"),
        (("[[class]]", "[[class]"), "not valid TOML"),
    ],
)
def test_bad_tables_name_the_file_and_key(tmp_path, change, message):
    path = _table(tmp_path, GOOD.replace(*change))
    with pytest.raises(InputError, match=message) as info:
        load_classes(path)
    assert str(path) in str(info.value)


def test_missing_table_file(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        load_classes(tmp_path / "nope.toml")
