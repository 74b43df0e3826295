import pytest

from hett_uav.citynav.formats import CityObject
from hett_uav.onboard.grounding import GroundingError, ground_instruction


def _obj(oid, name, x=0.0):
    return CityObject("m_block_1", oid, name, "Building", [x, 0.0, 10.0], [10.0, 10.0, 10.0], [],
                      [[x, 0.0], [x + 10, 0.0], [x + 10, 10.0], [x, 10.0]])


@pytest.fixture
def objects():
    names = ["Merton Hall", "Merton Road Garage", "Saint Aldate Church", "Royal Oak Tavern", "Fitzwilliam Museum"]
    objs = {i + 1: _obj(i + 1, n, 20.0 * i) for i, n in enumerate(names)}
    objs[99] = _obj(99, "")
    return objs


def names(found):
    return [g.name for g in found]


@pytest.mark.parametrize("text", ["Fly to Merton Hall", "fly to MERTON HALL", "the merton hal please",
                                  "the mertn hall, then stop"])
def test_case_and_typos_find_the_full_name(objects, text):
    assert names(ground_instruction(text, objects)) == ["Merton Hall"]


def test_partial_name_by_distinctive_word(objects):
    assert names(ground_instruction("the building next to the fitzwiliam", objects)) == ["Fitzwilliam Museum"]
    assert names(ground_instruction("near the tavern called royal oak", objects)) == ["Royal Oak Tavern"]


def test_two_landmarks_in_one_instruction(objects):
    found = names(ground_instruction("between Royal Oak Tavern and the Fitzwilliam Museum", objects))
    assert sorted(found) == ["Fitzwilliam Museum", "Royal Oak Tavern"]


def test_generic_words_that_end_no_name_do_not_ground(objects):
    with pytest.raises(GroundingError):
        ground_instruction("the road by the house", objects)


def test_a_generic_word_naming_one_landmark_grounds_on_it(objects):
    """The promise of partial names: "near the church" grounds when the map has exactly one church."""
    objs = {**objects, 7: _obj(7, "St Mary's Church", 200.0)}
    del objs[3]  # Saint Aldate Church
    found = ground_instruction("land near the church", objs)
    assert names(found) == ["St Mary's Church"] and "church" in found[0].how


def test_an_ambiguous_generic_word_is_refused_naming_the_candidates(objects):
    objs = {**objects, 7: _obj(7, "St Mary's Church", 200.0)}
    with pytest.raises(GroundingError) as info:
        ground_instruction("land near the church", objs, "m_block_1")
    assert "'Saint Aldate Church'" in str(info.value) and "'St Mary's Church'" in str(info.value)


def test_refusal_names_the_nearest_landmarks(objects):
    with pytest.raises(GroundingError) as info:
        ground_instruction("go to the Fitzroy Monument", objects, "m_block_1")
    msg = str(info.value)
    assert "m_block_1" in msg and "nearest known landmarks" in msg
    assert "hett-uav data landmarks --map m_block_1" in msg
    listed = msg.split("nearest known landmarks: ")[1]
    assert listed.startswith("'Fitzwilliam Museum'") and listed.count("'") == 10  # all five, nearest first


def test_no_named_landmarks_is_refused():
    with pytest.raises(GroundingError, match="no named landmarks"):
        ground_instruction("Merton Hall", {1: _obj(1, "")})


def test_centroid_of_the_footprint(objects):
    g = ground_instruction("Merton Hall", objects)[0]
    assert g.centroid_xy == pytest.approx((5.0, 5.0))


def test_longer_name_wins_over_its_prefix():
    objs = {1: _obj(1, "Aldi"), 2: _obj(2, "Aldi car park", 50.0)}
    assert names(ground_instruction("land in the Aldi car park", objs)) == ["Aldi car park"]
    assert names(ground_instruction("fly over Aldi", objs)) == ["Aldi"]
