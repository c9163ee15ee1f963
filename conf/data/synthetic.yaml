# Synthetic driving scenes (the embedded default), generated under the run dir when root is empty.
name: synthetic
root: ""
