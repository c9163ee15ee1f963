# nuScenes converted by `python -m recipe.fire_vla.data.nuscenes data.image_root=D data.root=DIR`:
# root = DIR (records.jsonl + splits.json), image_root = D (the nuScenes dataroot).
name: nuscenes
root: ???
image_root: ???
