# scannet with the fast front end (fast.yaml) on the paper's scannet settings (scannet-paper.yaml).
inherit_from: [scannet-paper.yaml, fast.yaml]
