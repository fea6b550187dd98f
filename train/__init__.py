"""fusion_train: the Gaussian YOLOv3 (Darknet-53) detector, its loss, data loading and training."""
