# Half the channels and a third of the residual blocks: CPU experiments.
name: small
width: 0.5
depth: 0.33
anchors: [[7, 10], [14, 24], [27, 43], [32, 97], [57, 64], [92, 109], [73, 175], [141, 178], [144, 291]]
