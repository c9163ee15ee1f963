# Random tiny Qwen2.5-VL built offline under the run dir (no download).
name: tiny
path: ""
