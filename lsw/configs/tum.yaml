# tum with the fast front end (fast.yaml) on the paper's tum settings (tum-paper.yaml).
inherit_from: [tum-paper.yaml, fast.yaml]
