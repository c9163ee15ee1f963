# Tabletop reaching: a table image + end-effector history + "pick up the <colour> block"
# -> 8 end-effector waypoints (x, y, z) relative to now, 0.25 s apart (recipe/fire_vla/tasks/reaching.py).
name: reaching
reward: reaching_3d         # 1 / (1 + mean squared waypoint distance / (5 cm)^2), registered by the task module
num_points: 8
dim: 3
horizons: {0.5s: 1, 1s: 3, 2s: 7}
severe_threshold: 0.1       # m
winsor_caps: [0.02, 0.05, 0.1, 0.2]
