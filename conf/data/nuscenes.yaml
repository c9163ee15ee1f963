# nuScenes from the raw tables (see README, "nuScenes"). root = the nuScenes dataroot.
name: nuscenes
root: ???
