# The reference cfg's training settings (Gaussian YOLOv3 on darknet): SGD, burn-in, steps, 512x512.
epochs: 100
batch: 16
imgsz: [512, 512]
optimizer: sgd
lr: 0.001
momentum: 0.9
weight_decay: 0.0005
burn_in: 1000
schedule: step
steps: [0.8, 0.9]
grad_clip: 10.0
amp: auto
