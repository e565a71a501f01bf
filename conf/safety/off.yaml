# No safety layer: the policy's action goes to the env unchanged.
enabled: false
