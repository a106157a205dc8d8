"""Data: the PairUAV format (`pairuav`), its checker (`check`) and, later, the synthetic world and loaders."""
