# About 14 minutes on a 2-core CPU with AVX-512 BF16 (training 1.1x as long without bf16 in hardware): the nano model at
# 416x256 in all four scene layouts.
name: default
# Recording per subset and split, shared over layouts, flights and repeats. Training flies each pattern twice in
# each layout, each flight with its own seed (scene, lighting, flight draw): 32 recordings of 1.15 s a subset,
# 7 frames each once k = 40 scans at 100 Hz (the paper's 400 ms) have been gathered. Val and test fly one
# recording of 1.7 s and 2.2 s per layout (13 and 18 frames): 896 / 208 / 288 samples. Twice the flights, two
# thirds as long, for about as many samples, lifted the fused model's low-light row in three worlds and halved
# its spread over training seeds (EXPERIMENTS.md, "More, shorter training flights").
seconds: {train: 36.8, val: 6.8, test: 8.8}
train_flights: 2
k: 40
model: nano
# 416x256 (targets of 13-31 x 7-16 px), bf16 where the CPU computes it in hardware, the channels-last layout, and
# GIoU on the box means: the input size and GIoU lifted the fused model's low-light row, whose boxes missed IoU 0.5
# at 320x192 (28 to 69 on the world of seed 0; still its weakest row in some worlds and training draws); bf16 and channels-last train the larger input in 1.1x the time float32 trained 320x192
# (EXPERIMENTS.md, "A larger input in the same time, and GIoU").
imgsz: [416, 256]
# 15 epochs of 896 samples: 1680 steps, as the 1664 of 16 epochs on the 832 of one flight per pattern.
epochs: 15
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
