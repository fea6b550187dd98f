# The paper's detector: Gaussian YOLOv3 with the full Darknet-53 (61.5 M parameters).
name: full
width: 1.0
depth: 1.0
anchors: [[7, 10], [14, 24], [27, 43], [32, 97], [57, 64], [92, 109], [73, 175], [141, 178], [144, 291]]
