# About a quarter of an hour on a 2-core CPU: the nano model at 320x192 in all four scene layouts.
name: default
seconds: {train: 24.0, val: 6.0, test: 8.0}  # recording per subset and split, shared over layouts and flights
k: 20
model: nano
imgsz: [320, 192]
epochs: 16
batch: 8
lr: 0.002
optimizer: adam
val_every: 2
method: discretized
gamma: 0.1
# No augmentation: measured at about 600 steps of the nano model (an earlier, smaller default), flips and zooms
# cost more than they give. Val mAP-50 (%) of the fused model at epoch 8: none 28.9 (of a 16-epoch run), flips
# only 6.6 and zoom + shift only 0.9 (8-epoch runs), all default augmentations 0.01 (16 epochs).
augment: {hflip: 0.0, scale: 0.0, translate: 0.0, hue: 0.0, saturation: 1.0, exposure: 1.0}
layouts: [field, street, forest, hangar]
