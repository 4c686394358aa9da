"""Plant physics: the paper's SH + DSH model (:mod:`.model`), the high-fidelity simulation
plant (:mod:`.hifi`) and the plant's present DCS controller (:mod:`.dcs`)."""
