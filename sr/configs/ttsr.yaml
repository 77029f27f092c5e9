# TTSR on a SynXray-S-style set, thesis settings (SPEC 7, thesis 6.3.1); a GPU run.
#   synxray sr train sr/configs/ttsr.yaml
# Deviation (docs/sr.md, Deviations): the texture extractor trains at train.lr_lte 1e-5 (official TTSR code); the thesis gives only lr 1e-4.
# Pretrained VGG19: add vgg19_weights: /path/vgg19.pth to network and PerceptualLoss.
# min_test_angle 0: 400 training pairs and their +-45 degree references leave no test-grid angle 10 degrees
# from every training view (issue 25 item 2); these runs are held out by angle only: test on another CT
# with data.test_source=phantom (or python -m synxray.sr.multiseed --test-source phantom).
name: TTSR
seed: 0
device: auto
network: {type: TTSR, n_feats: 64, n_res_blocks: [16, 16, 8, 4], in_channels: 3}
losses:
  - {type: L1Loss, weight: 1.0}
  - {type: AdversarialLoss, weight: 1.0e-3}
  - {type: PerceptualLoss, weight: 1.0e-2, layer: relu5_1}
  - {type: TransferalPerceptualLoss, weight: 1.0e-2}
discriminator: {type: Discriminator, n_feats: 32}
data: {source: chest_ct, volume_size: 512, image_size: 512, n_train: 400, n_val: 10, n_test: 40, min_test_angle: 0, crop: 160,
       crops_per_pair: 5, kernels: [pil_bicubic]}
train: {epochs: 100, batch_size: 4, lr: 1.0e-4, betas: [0.9, 0.999], eps: 1.0e-8, warmup_epochs: 2}
