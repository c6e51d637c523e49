"""The benchmark table's reference row: the GT object is named for what it is, and the table says why it is not an
upper bound (issue 21: it scored below ours)."""
from decoupled_gaussian.bench.report import GT_OBJECT_NOTE, markdown


def test_the_gt_object_row_is_a_reference_and_the_table_says_why():
    results = {"suite": "s", "cases": {"a": {"ours": {"object_psnr": 27.6}}}, "mean": {"ours": {"object_psnr": 27.6}},
               "reference": {"a": {"object_psnr": 24.48}}, "errors": {}, "lpips": None, "fid": None, "wall_s": 1}
    table = markdown(results)
    rows = [line for line in table.splitlines() if line.startswith("| GT mesh as Gaussians (reference) |")]
    assert len(rows) == 2 and all("24.48" in r for r in rows)  # the mean table and the case's
    assert "upper bound" not in table.replace(GT_OBJECT_NOTE, "")
    assert GT_OBJECT_NOTE in table and "not an upper bound" in GT_OBJECT_NOTE
