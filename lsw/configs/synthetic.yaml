# synthetic with the fast front end (fast.yaml) on the paper's synthetic settings (synthetic-paper.yaml).
inherit_from: [synthetic-paper.yaml, fast.yaml]
