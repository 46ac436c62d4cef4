# The variants of docs/design.md section 2, in the order of its table (the rows `compare` and the help list).
# Each is the preset NAME.yaml beside this file; a YAML file of the same shape anywhere is a variant too.
- photometric
- mp-ungated
- mp-gated
- wj-photo
- wj-uniform
- wj-fb
- full-uniform
- rrto
- rrto-graph
- rrto-graph-photometric-start
- rrto-graph-loops
