# Stage I (AB criterion): recipes/find_iv.py. Every top-level key is a flag (--max-lag 8, --data path, ...).
data: null               # dataset directory (c2l_rl.save_demonstrations); null = generate a Linear one below
max_lag: 8               # w: lags 1..w are tested
alpha: null              # level of each lag's test; null = min(0.01, 10 / n)
regression: linear       # linear (2SLS) or nonlinear (sieve 2SLS on random features)
instrument: state_action # state_action: z = (s_{t-k}, a_{t-k-1}); state: z = s_{t-k} (the paper's criterion)
test: auto               # auto, combined (HSIC + moment test), hsic, moment
block_length: null       # pairs per block of the serial-dependence null; null = automatic
seed: 0
plot: find_iv.png        # PNG of p-value vs lag (null = no plot)

# The generated Linear dataset (used when data is null): the LQR expert under k-TCN confounding.
generate:
  num_trajectories: 20
  max_steps: 1000
  duration: 3            # d: the valid lag is d - 1
  distribution: uniform
  scale: 0.5             # std of the confounder u (weights all ones, no extra action noise)
