# Thesis-scale TTSR-FD (SPEC 7, thesis 6.3.1) in time slices on an accelerator (issue 13 item 13).
#   python -m synxray.sr.slices sr/configs/full_ttsr_fd.yaml --slice-s 480 --max-mb 60
# Deviation (docs/sr.md, Deviations): the texture extractor trains at train.lr_lte 1e-5 (official TTSR code); the thesis gives only lr 1e-4.
# Deviation: FDLoss is the mean modulus over rfft2's half spectrum; the thesis's Eq. 5-4 reads as 0.51-1.27x that, a factor on the effective lambda_fd.
# Full networks, 160x160 crops, all losses after the 2 warm-up epochs; device auto (cuda when present).
# Pretrained VGG19: add vgg19_weights: /path/vgg19.pth to network and PerceptualLoss (random init without).
# last.pt: 120.2 MB with exact resume (train.checkpoint_precision fp32), 59.9 MB with fp16 (approximate
# resume); the slice script picks fp16 at --max-mb 60 (sr/RESULTS.md section 3).
# min_test_angle 0: 400 training pairs and their +-45 degree references leave no test-grid angle 10 degrees
# from every training view (issue 25 item 2); these runs are held out by angle only: test on another CT
# with data.test_source=phantom (or python -m synxray.sr.multiseed --test-source phantom).
name: TTSR-FD-full
seed: 0
device: auto
network: {type: TTSR, n_feats: 64, n_res_blocks: [16, 16, 8, 4], in_channels: 3}
losses:
  - {type: L1Loss, weight: 1.0}
  - {type: FDLoss, weight: 1.0e-2, norm: backward}
  - {type: AdversarialLoss, weight: 1.0e-3}
  - {type: PerceptualLoss, weight: 1.0e-2, layer: relu5_1}
  - {type: TransferalPerceptualLoss, weight: 1.0e-2}
# Critic: the average-pool head (512 -> 256 -> 1, 4.84 M parameters), not the official flatten head of the
# other thesis configs (12800 -> 1024 -> 1 at 160^2, 17.82 M): with it last.pt would be 223 MB (fp32) /
# 112 MB (fp16), above the 60 MB carried between slices.
discriminator: {type: Discriminator, n_feats: 32, head: avgpool}
data: {source: chest_ct, volume_size: 512, image_size: 512, n_train: 400, n_val: 10, n_test: 40, min_test_angle: 0, crop: 160,
       crops_per_pair: 5, kernels: [pil_bicubic], cache_dir: .cache/sr}
train: {epochs: 100, batch_size: 4, lr: 1.0e-4, lr_lte: 1.0e-5, warmup_epochs: 2, checkpoint_every: 500,
        best_fp16: true, out_dir: runs/full_ttsr_fd, progress: false}
