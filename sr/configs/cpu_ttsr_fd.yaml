# CPU experiment (sr/RESULTS.md): TTSR-FD = TTSR + FD loss (weight 1e-2), a fixed small budget.
#   nice -n 10 synxray sr train sr/configs/cpu_ttsr_fd.yaml
# Deviation (docs/sr.md, Deviations): the texture extractor trains at train.lr_lte 1e-5 (official TTSR code); the thesis gives only lr 1e-4.
# Deviation: FDLoss is the mean modulus over rfft2's half spectrum; the thesis's Eq. 5-4 reads as 0.51-1.27x that, a factor on the effective lambda_fd.
# On 48^2 crops FD/L1 is about 3.2x smaller than on the thesis's 160^2, so lambda_fd 1e-2 here weighs like its 3.1e-3 (3e-2 like its 1e-2).
# Budget: train.max_steps generator steps, batch 4, 48x48 HR crops (12x12 LR) from 128x128 views
# of the real chest CT; adversarial/perceptual terms omitted (no pretrained VGG19 here, and the
# budget is shorter than the thesis's 2 warm-up epochs of reconstruction loss alone).
name: TTSR-FD
seed: 0
device: cpu
network: {type: TTSR, n_feats: 32, n_res_blocks: [2, 2, 1, 1], in_channels: 3, global_residual: true}
losses:
  - {type: L1Loss, weight: 1.0}
  - {type: FDLoss, weight: 1.0e-2}
data: {source: chest_ct, volume_size: 128, image_size: 128, n_train: 60, n_val: 4, n_test: 12, crop: 48,
       crops_per_pair: 5, kernels: [pil_bicubic], cache_dir: .cache/sr}
train: {epochs: 1000, max_steps: 200, batch_size: 4, lr: 1.0e-4, val_every: 5, log_every: 10,
        out_dir: runs/cpu_ttsr_fd, threads: 1, progress: true}
