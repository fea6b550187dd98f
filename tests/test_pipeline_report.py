"""The demo report's paper table: the paper's Table III in the layout of ours."""

from __future__ import annotations

from fusion_pipeline.report import paper_table_markdown


def test_paper_table_has_our_rows_and_the_papers_values() -> None:
    lines = paper_table_markdown().splitlines()
    assert lines[0] == "| test subset | vision-only | LiDAR-only | fused (smooth / gamma=0.1) |"
    assert lines[1] == "|---|---|---|---|"
    assert lines[2:] == ["| GL | 84.64 | 98.68 | 98.51 |", "| LL | 94.29 | 98.74 | 97.59 |",
                         "| CD | 39.61 | 99.00 | 99.86 |", "| SUM | 80.66 | 98.76 | 98.50 |",
                         "| GL-D+SUM | 76.09 | 89.60 | 94.60 |"]
