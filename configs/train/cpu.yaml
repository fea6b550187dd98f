# Short runs on a CPU: Adam, a small input, cosine schedule (pair with --model nano or small).
epochs: 30
batch: 8
imgsz: [320, 192]
optimizer: adam
lr: 0.002
weight_decay: 0.0005
burn_in: 50
schedule: cosine
grad_clip: 10.0
amp: off
