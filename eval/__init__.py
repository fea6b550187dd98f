"""fusion_eval: detection matching, AP / mAP and the paper's Table III reports."""
