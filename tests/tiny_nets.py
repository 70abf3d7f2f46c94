"""The networks of the trainer tests. What those tests check (resume, sharding, the population's bookkeeping, the
loops' files) does not depend on the layer widths or on how the mission GRU runs, and most of the suite's time is
spent compiling trainers: so the widths are tiny and the GRU runs as one scan (`mission_gru="scan"`, the same
function as the prefix forest, whose unrolled gradient compiles about 4.5x slower; tests/test_ppo_network.py checks
they agree). Tests of the network itself or of committed checkpoints use the real one."""

from train.network import NetworkConfig

# the paper's widths, compiling fast: for tests whose numbers depend on the widths
FAST_NET = NetworkConfig(mission_gru="scan")
TINY_NET = NetworkConfig(conv_features=(4, 4, 4), direction_features=4, embed_dim=4, gru_features=8, hidden=(16,),
                         mission_gru="scan")  # fmt: skip
# the same network as command-line flags of the trainers
TINY_NET_FLAGS = ["--network-conv-features", "4,4,4", "--network-direction-features", "4", "--network-embed-dim", "4",
                  "--network-gru-features", "8", "--network-hidden", "16", "--network-mission-gru", "scan"]  # fmt: skip
