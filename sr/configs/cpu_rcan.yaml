# CPU experiment (sr/RESULTS.md): RCAN (SISR), L1, the same budget and data as cpu_ttsr.yaml.
#   nice -n 10 synxray sr train sr/configs/cpu_rcan.yaml
name: RCAN
seed: 0
device: cpu
network: {type: RCAN, n_feats: 32, n_resgroups: 2, n_resblocks: 3, reduction: 16, in_channels: 3, global_residual: true}
losses:
  - {type: L1Loss, weight: 1.0}
data: {source: chest_ct, volume_size: 128, image_size: 128, n_train: 60, n_val: 4, n_test: 12, crop: 48,
       crops_per_pair: 5, kernels: [pil_bicubic], cache_dir: .cache/sr}
train: {epochs: 1000, max_steps: 200, batch_size: 4, lr: 1.0e-4, val_every: 5, log_every: 10,
        out_dir: runs/cpu_rcan, threads: 1, progress: false}
