import pytest

from foundation.errors import InputError
from foundation.patients import read_patients

HEADER = "patient\tstage\timage\tmask\tcenter\toutlet\tinlets\n"


def _sheet(tmp_path, body, header=HEADER):
    path = tmp_path / "patients.tsv"
    path.write_text(header + body)
    return path


def test_reads_rows_with_landmarks(tmp_path):
    rows = read_patients(_sheet(tmp_path, "p1\tpre\timg/a.nii.gz\t\t1,2,3\t4,5,6\t7,8,9;10,11,12\n"
                                          "p1\tpost\t/abs/b.nii.gz\tm.nii.gz\t\t\t\n"))
    assert [(r.patient, r.stage) for r in rows] == [("p1", "pre"), ("p1", "post")]
    assert rows[0].image == tmp_path / "img" / "a.nii.gz"
    assert rows[1].image.as_posix() == "/abs/b.nii.gz" and rows[1].mask == tmp_path / "m.nii.gz"
    assert rows[0].center_mm == (1.0, 2.0, 3.0) and rows[0].outlet_mm == (4.0, 5.0, 6.0)
    assert rows[0].inlets_mm == ((7.0, 8.0, 9.0), (10.0, 11.0, 12.0))
    assert rows[1].center_mm is None and rows[1].inlets_mm == ()


@pytest.mark.parametrize("body, message", [
    ("p1\tpre\ta\n p1\tpre\tb\n", "duplicate row"),
    ("../p\tpre\ta\n", "unsafe or empty patient id"),
    ("p;rm\tpre\ta\n", "unsafe or empty patient id"),
    ("p 1\tpre\ta\n", "unsafe or empty patient id"),
    ("\tpre\ta\n", "unsafe or empty patient id"),
    ("p1\tduring\ta\n", "stage must be one of"),
    ("p1\tpre\t\n", "empty path"),
])
def test_bad_rows(tmp_path, body, message):
    with pytest.raises(InputError, match=message) as err:
        read_patients(_sheet(tmp_path, body, "patient\tstage\timage\n"))
    assert "patients.tsv" in str(err.value)


def test_bad_landmark(tmp_path):
    with pytest.raises(InputError, match="three finite numbers"):
        read_patients(_sheet(tmp_path, "p1\tpre\ta\t\t1,2\t\t\n"))


def test_missing_column_and_file(tmp_path):
    with pytest.raises(InputError, match="missing column"):
        read_patients(_sheet(tmp_path, "p1\tpre\n", "patient\tstage\n"))
    with pytest.raises(InputError, match="not found"):
        read_patients(tmp_path / "nope.tsv")
    with pytest.raises(InputError, match="unknown column"):
        read_patients(_sheet(tmp_path, "p1\tpre\ta\tx\n", "patient\tstage\timage\tweight\n"))


def test_dicom_series_and_own_segmentation_columns(tmp_path):
    header = "patient\tstage\timage\tseries\tsegmentation\tmask\n"
    rows = read_patients(_sheet(tmp_path, "p1\tpre\tdicom/P001\t1.2.840.113619.2.55.3\tseg/p1_pre.nii.gz\tref.nii.gz\n"
                                          "p1\tpost\tp1_post.nii.gz\t\t\t\n", header))
    assert rows[0].image == tmp_path / "dicom" / "P001" and rows[0].series == "1.2.840.113619.2.55.3"
    assert rows[0].segmentation == tmp_path / "seg" / "p1_pre.nii.gz"
    assert rows[0].mask == tmp_path / "ref.nii.gz"                # the reference stays a reference
    assert rows[1].series is None and rows[1].segmentation is None
    with pytest.raises(InputError, match="SeriesInstanceUID"):
        read_patients(_sheet(tmp_path, "p1\tpre\tdicom\tT2 HASTE\t\t\n", header))
