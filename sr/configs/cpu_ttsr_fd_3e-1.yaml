# CPU experiment (sr/RESULTS.md section 1.4, the pending 5000-step FD runs): TTSR-FD with FD weight 3e-1.
#   nice -n 10 synxray sr train sr/configs/cpu_ttsr_fd_3e-1.yaml
# Deviation (docs/sr.md, Deviations): the texture extractor trains at train.lr_lte 1e-5 (official TTSR code); the thesis gives only lr 1e-4.
# Deviation: FDLoss is the mean modulus over rfft2's half spectrum; the thesis's Eq. 5-4 reads as 0.51-1.27x that, a factor on the effective lambda_fd.
# On 48^2 crops FD/L1 is about 3.2x smaller than on the thesis's 160^2, so lambda_fd 1e-2 here weighs like its 3.1e-3 (3e-2 like its 1e-2).
# 3e-1 is the thesis's Table 9 top weight 0.1 after the crop rescale (FD/L1 is about 3.2x smaller on 48^2
# crops than on the thesis's 160^2: docs/sr.md), so that a peak at the thesis's 1e-2 (3e-2 here) could show.
# Budget: train.max_steps generator steps, batch 4, 48x48 HR crops (12x12 LR) from 128x128 views
# of the real chest CT; adversarial/perceptual terms omitted (no pretrained VGG19 here, and the
# budget is shorter than the thesis's 2 warm-up epochs of reconstruction loss alone).
name: TTSR-FD-3e-1
seed: 0
device: cpu
network: {type: TTSR, n_feats: 32, n_res_blocks: [2, 2, 1, 1], in_channels: 3, global_residual: true}
losses:
  - {type: L1Loss, weight: 1.0}
  - {type: FDLoss, weight: 3.0e-1, norm: backward}
data: {source: chest_ct, volume_size: 128, image_size: 128, n_train: 60, n_val: 4, n_test: 12, crop: 48,
       crops_per_pair: 5, kernels: [pil_bicubic], cache_dir: .cache/sr}
train: {epochs: 1000, max_steps: 200, batch_size: 4, lr: 1.0e-4, val_every: 5, log_every: 10,
        out_dir: runs/cpu_ttsr_fd_3e-1, threads: 1, progress: false}
