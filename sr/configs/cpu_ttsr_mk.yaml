# CPU experiment (sr/RESULTS.md section 2.1): TTSR-MK = TTSR + a random PIL kernel per sample, no dual model (thesis 6.4).
#   nice -n 10 synxray sr train sr/configs/cpu_ttsr_mk.yaml
# Deviation (docs/sr.md, Deviations): the texture extractor trains at train.lr_lte 1e-5 (official TTSR code); the thesis gives only lr 1e-4.
# The control that separates TTSR-DMK's two changes: TTSR-MK - TTSR is the kernels' effect,
# TTSR-DMK - TTSR-MK the dual closed loop's. Identical to cpu_ttsr_dmk.yaml except the DualLoss line:
# the same data draw (data.sample_seed picks the same crops, flips and per-sample kernels), the same network.
# Budget: train.max_steps generator steps, batch 4, 48x48 HR crops (12x12 LR) from 128x128 views
# of the real chest CT; adversarial/perceptual terms omitted (no pretrained VGG19 here, and the
# budget is shorter than the thesis's 2 warm-up epochs of reconstruction loss alone).
name: TTSR-MK
seed: 0
device: cpu
network: {type: TTSR, n_feats: 32, n_res_blocks: [2, 2, 1, 1], in_channels: 3, global_residual: true}
losses:
  - {type: L1Loss, weight: 1.0}
data: {source: chest_ct, volume_size: 128, image_size: 128, n_train: 60, n_val: 4, n_test: 12, crop: 48,
       crops_per_pair: 5, kernels: [pil_bicubic, pil_bilinear, pil_nearest], cache_dir: .cache/sr}
train: {epochs: 1000, max_steps: 200, batch_size: 4, lr: 1.0e-4, val_every: 5, log_every: 10,
        out_dir: runs/cpu_ttsr_mk, threads: 1, progress: false}
