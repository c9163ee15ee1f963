# Driving (the paper's task): a front image + ego history -> 6 ego-frame waypoints (x, y), 0.5 s apart.
name: driving
reward: trajectory          # Eq. 1: 1 / (1 + mean squared waypoint distance)
num_points: 6
dim: 2
horizons: {1s: 1, 2s: 3, 3s: 5}
severe_threshold: 10.0      # m
winsor_caps: [3.0, 5.0, 10.0, 20.0]
