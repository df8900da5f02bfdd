# The CPU demo's recipe, one change at a time: the base is conf/synthetic.yaml with stride-8 image features,
# peak rate 2e-3 and class weights at full strength (power 1), the stride4_lr4e-3_cw0.75 arm the demo as it
# ships; its length follows the CPU (trainer.by_precision: 7 epochs = 448 updates in fp32, 16 epochs = 1024 in
# bf16-mixed), 3 seeds: a weight average for evaluation
# (optim.ema_decay 0.99: about the last 100 updates), a shorter warm-up (10 updates against 40), a higher peak
# rate (4e-3 against 2e-3), batch 4 (the same samples in half the updates), no class weighting (the demo
# over-predicts occupied space: precision about 78 % against recall 96 %), and image features at stride 4
# (24x44 cells of the 96x176 images) instead of 8; on top of stride 4, the class weights tempered to their square
# root (model.class_weight_power 0.5: the occupied classes' lead over free about 4-7x instead of 16-50x) and the
# higher peak rate; on top of both (stride 4, 4e-3), the class weights tempered to the power 0.75: the demo as it ships.
#   python -m h3o.sweep conf/sweeps/demo_recipe.yaml [--dry-run] [--seeds 0] [--publish]
# About 7 minutes a run on 2 idle AMD EPYC cores in fp32 (the demo's training and its evaluation).
name: demo_recipe
description: >
  The CPU demo's recipe at stride-8 features against one change each: weight average, shorter warm-up,
  higher peak rate, batch 4, no class weighting, stride-4 features; on stride 4, tempered class weights and
  the higher peak rate; on both, class weights to the power 0.75 (the demo as it ships); the demo's own
  length on each CPU.
base: [conf/synthetic.yaml]
overrides:
  - model.backbone.stride=8  # the base recipe: stride-8 features, peak rate 2e-3, full class weights; stride4_lr4e-3_cw0.75 is the demo as it ships
  - optim.lr=2.0e-3
  - model.class_weight_power=1.0
  - trainer.progress_bar=false
seeds: [0, 1, 2]
out_dir: runs/sweeps/demo_recipe
variants:
  base: []
  ema0.99: [optim.ema_decay=0.99]
  warmup10: [optim.warmup_steps=10]
  lr4e-3: [optim.lr=4.0e-3]
  batch4: [data.batch_size=4]
  no_class_weights: [model.class_weighting=none]
  stride4: [model.backbone.stride=4]
  stride4_cw0.5: [model.backbone.stride=4, model.class_weight_power=0.5]
  stride4_lr4e-3: [model.backbone.stride=4, optim.lr=4.0e-3]
  stride4_lr4e-3_cw0.75: [model.backbone.stride=4, optim.lr=4.0e-3, model.class_weight_power=0.75]
findings:
  - {gain: ema0.99, over: base, label: "a weight average (decay 0.99) for evaluation"}
  - {gain: warmup10, over: base, label: "a warm-up of 10 updates instead of 40"}
  - {gain: lr4e-3, over: base, label: "peak learning rate 4e-3 instead of 2e-3"}
  - {gain: batch4, over: base, label: "batch 4 instead of 2 (half the updates)"}
  - {gain: no_class_weights, over: base, label: "no class weighting"}
  - {gain: no_class_weights, over: base, metric: precision, label: "no class weighting: occupancy precision"}
  - {gain: no_class_weights, over: base, metric: iou_car, label: "no class weighting: car IoU"}
  - {gain: stride4, over: base, label: "image features at stride 4 instead of 8"}
  - {gain: stride4, over: base, metric: iou_car, label: "stride 4: car IoU"}
  - {gain: stride4, over: base, metric: rayiou, label: "stride 4: RayIoU"}
  - {gain: stride4_cw0.5, over: stride4, label: "at stride 4: class weights tempered to their square root"}
  - {gain: stride4_cw0.5, over: stride4, metric: precision, label: "at stride 4, tempered class weights: occupancy precision"}
  - {gain: stride4_cw0.5, over: stride4, metric: iou_car, label: "at stride 4, tempered class weights: car IoU"}
  - {gain: stride4_cw0.5, over: stride4, metric: miou_shared, label: "at stride 4, tempered class weights: mIoU over the classes both runs score"}
  - {gain: stride4_cw0.5, over: stride4, metric: rayiou, label: "at stride 4, tempered class weights: RayIoU"}
  - {gain: stride4_cw0.5, over: stride4, metric: fscore, label: "at stride 4, tempered class weights: F-score"}
  - {gain: stride4_lr4e-3, over: stride4, label: "at stride 4: peak learning rate 4e-3 instead of 2e-3"}
  - {gain: stride4_lr4e-3, over: stride4, metric: iou_car, label: "at stride 4, peak rate 4e-3: car IoU"}
  - {gain: stride4_lr4e-3, over: stride4, metric: rayiou, label: "at stride 4, peak rate 4e-3: RayIoU"}
  - {gain: stride4_lr4e-3_cw0.75, over: stride4_lr4e-3, label: "on the demo: class weights to the power 0.75"}
  - {gain: stride4_lr4e-3_cw0.75, over: stride4_lr4e-3, metric: iou_car, label: "on the demo, class weights to the power 0.75: car IoU"}
  - {gain: stride4_lr4e-3_cw0.75, over: stride4_lr4e-3, metric: miou_shared, label: "on the demo, class weights to the power 0.75: mIoU over the classes both runs score"}
  - {gain: stride4_lr4e-3_cw0.75, over: stride4_lr4e-3, metric: rayiou, label: "on the demo, class weights to the power 0.75: RayIoU"}
  - {gain: stride4_lr4e-3_cw0.75, over: stride4_lr4e-3, metric: precision, label: "on the demo, class weights to the power 0.75: occupancy precision"}
