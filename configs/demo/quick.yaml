# The smoke path: shows in about a minute that the chain works, not accuracy.
# One scene layout, the shortest recordings (1 s), a tiny input, two epochs, no augmentation.
name: quick
seconds: {train: 4.0, val: 1.0, test: 1.0}  # recording per subset and split, shared over layouts and flights
k: 10
model: nano
imgsz: [128, 96]
epochs: 2
batch: 8
lr: 0.003
optimizer: adam
val_every: 2
method: discretized
gamma: 0.1
augment: {hflip: 0.0, scale: 0.0, translate: 0.0, hue: 0.0, saturation: 1.0, exposure: 1.0}
layouts: [field]
track_seconds: 1.5  # each of Table IV's four flights
