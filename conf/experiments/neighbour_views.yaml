# Rays from 6 neighbouring poses (t-3 .. t+3, 2.5 m apart along the street) beside the current cameras',
# each at weight 0.3 (RenderOcc's). The synthetic benchmark with neighbour labels lives in its own folder
# (the same scenes as data/synthetic_cpu; generating them takes about 3.5 times as long). Use after
# conf/synthetic.yaml:
#   python -m h3o.fit --conf conf/synthetic.yaml --conf conf/experiments/neighbour_views.yaml
name: neighbour_views
data:
  root: data/synthetic_cpu_nb6
  transform: {flip_prob: 0.0}  # the horizontal flip does not mirror neighbour views
  synthetic: {neighbours: 6}
  neighbour_views: 6
model:
  renderer: {neighbour_weight: 0.3}
