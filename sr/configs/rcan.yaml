# RCAN SISR baseline (thesis 6.3.2), retrained on the SISR form of the set (reference ignored).
#   synxray sr train sr/configs/rcan.yaml
# min_test_angle 0: 400 training pairs and their +-45 degree references leave no test-grid angle 10 degrees
# from every training view (issue 25 item 2); these runs are held out by angle only: test on another CT
# with data.test_source=phantom (or python -m synxray.sr.multiseed --test-source phantom).
name: RCAN
seed: 0
device: auto
network: {type: RCAN, n_feats: 64, n_resgroups: 10, n_resblocks: 20, reduction: 16, in_channels: 3}
losses:
  - {type: L1Loss, weight: 1.0}
data: {source: chest_ct, volume_size: 512, image_size: 512, n_train: 400, n_val: 10, n_test: 40, min_test_angle: 0, crop: 160,
       crops_per_pair: 5, kernels: [pil_bicubic]}
train: {epochs: 100, batch_size: 4, lr: 1.0e-4, betas: [0.9, 0.999], eps: 1.0e-8}
