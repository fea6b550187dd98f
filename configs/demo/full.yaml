# The paper's setting, for a GPU: the full model at 512x512, SGD, the training's default augmentations.
name: full
seconds: {train: 120.0, val: 30.0, test: 40.0}  # recording per subset and split, shared over layouts and flights
k: 40
model: full
imgsz: [512, 512]
epochs: 100
batch: 16
lr: 0.001
optimizer: sgd
val_every: 1
method: discretized
gamma: 0.1
augment: {}  # the training config's defaults
layouts: [field, street, forest, hangar]
