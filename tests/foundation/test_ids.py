import pytest

from foundation.errors import InputError
from foundation.ids import check_inside, check_patient_id, check_stage, resolve_input_path


@pytest.mark.parametrize("good", ["syn0001", "P-12_b", "a", "7x"])
def test_safe_ids_pass(good):
    assert check_patient_id(good) == good


@pytest.mark.parametrize("bad", ["", "../x", "a/b", "a b", "a;rm -rf", "'q'", '"q"', "$(x)", "-x", ".hidden",
                                 "a\nb", "x" * 65, None, 12, "/abs"])
def test_unsafe_ids_rejected(bad):
    with pytest.raises(InputError, match="unsafe or empty patient id"):
        check_patient_id(bad, "patients.tsv")


def test_stage():
    assert check_stage("pre") == "pre"
    with pytest.raises(InputError, match="stage must be one of"):
        check_stage("during")


def test_paths(tmp_path):
    assert resolve_input_path("img.nii.gz", tmp_path) == tmp_path / "img.nii.gz"
    assert resolve_input_path("/data/img.nii.gz", tmp_path).as_posix() == "/data/img.nii.gz"
    with pytest.raises(InputError, match="control characters"):
        resolve_input_path("a\nb", tmp_path)
    with pytest.raises(InputError, match="outside the results folder"):
        check_inside(tmp_path / "res" / ".." / ".." / "etc", tmp_path / "res")
    assert check_inside(tmp_path / "res" / "p1", tmp_path / "res") == (tmp_path / "res" / "p1").resolve()
