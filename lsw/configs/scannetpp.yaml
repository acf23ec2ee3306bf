# scannetpp with the fast front end (fast.yaml) on the paper's scannetpp settings (scannetpp-paper.yaml).
inherit_from: [scannetpp-paper.yaml, fast.yaml]
