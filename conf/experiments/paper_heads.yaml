# The paper's renderer design: density from its own 1x1x1 convolution of the occupancy features and
# 2D semantics from a separate semantic head (the demo renders both from the occupancy logits;
# docs/MODEL.md, "Options beyond the paper"). Use after a base config:
#   python -m h3o.fit --conf conf/synthetic.yaml --conf conf/experiments/paper_heads.yaml
name: paper_heads
model:
  renderer: {density_from: features}
  aux:
    semantics: {from_occupancy: false}
