# replica with the fast front end (fast.yaml) on the paper's replica settings (replica-paper.yaml).
inherit_from: [replica-paper.yaml, fast.yaml]
