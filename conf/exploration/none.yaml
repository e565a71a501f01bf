# No exploration noise: the deterministic policy collects the data.
kind: none
