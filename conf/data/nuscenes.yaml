# nuScenes converted by `python -m recipe.fire_vla.data.nuscenes --dataroot D --out DIR`:
# root = DIR (records.jsonl + splits.json), image_root = D (the nuScenes dataroot).
name: nuscenes
root: ???
image_root: ???
