# 8-14 minutes on a 2-core CPU with AVX-512 BF16 (8.0 at commit 3bdbf1f, 13.4 at 28da238 in a slower session; training
# 1.1x as long without bf16 in hardware): the nano model at 416x256 in all four scene layouts.
name: default
# Recording per subset and split, shared over layouts and flights: 1.7 s per training and val recording and
# 2.2 s per test recording, of which k = 40 scans at 100 Hz (the paper's 400 ms) leave 1.3 s and 1.8 s of
# frames: 832 / 208 / 288 samples, as many as at the k = 20 of earlier versions.
seconds: {train: 27.2, val: 6.8, test: 8.8}
k: 40
model: nano
# 416x256 (targets of 13-31 x 7-16 px), bf16 where the CPU computes it in hardware, the channels-last layout, and
# GIoU on the box means: the input size and GIoU lifted the fused model's low-light row, whose boxes missed IoU 0.5
# at 320x192 (28 to 69 on the world of seed 0; still its weakest row in some worlds and training draws); bf16 and channels-last train the larger input in 1.1x the time float32 trained 320x192
# (EXPERIMENTS.md, "A larger input in the same time, and GIoU").
imgsz: [416, 256]
epochs: 16
batch: 8
lr: 0.002
optimizer: adam
val_every: 2
method: discretized
gamma: 0.1
# Flips and zooms, a zoom moving the scene in range (XYZ as a sensor would see it nearer or farther); no shift
# and no colour jitter. Measured by experiments/recipe_study.py on this preset's recordings (EXPERIMENTS.md,
# "The training recipe"): flips took LiDAR-only from 6.5 to 63-69 % test SUM (k = 40, two seeds), and the range
# zoom took fused from 55 to 63 % (one seed).
augment: {hflip: 0.5, scale: 0.25, translate: 0.0, hue: 0.0, saturation: 1.0, exposure: 1.0, xyz_zoom: range}
loss: {box: nll+giou}
amp: native
channels_last: true
layouts: [field, street, forest, hangar]
