"""Training the learned proposer (`cnos train-proposer`) on datasets rendered by `cnos-render-scene`."""
