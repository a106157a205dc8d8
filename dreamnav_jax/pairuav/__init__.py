"""The PairUAV benchmark: the capture protocol (`geometry`), the on-disk format (`dataset`), `check`,
`metrics`, the predictions file (`predictions`) and the submission (`submit`). No model code here."""
