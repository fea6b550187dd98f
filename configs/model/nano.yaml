# An eighth of the channels, one block per stage: tests, demos and quick CPU runs.
name: nano
width: 0.125
depth: 0.1
anchors: [[7, 10], [14, 24], [27, 43], [32, 97], [57, 64], [92, 109], [73, 175], [141, 178], [144, 291]]
