# The four shared Fabrica assemblies on the three workcell presets, seed 0, planned end to
# end (validated). Run from anywhere:
#   assemblyopt sweep experiments/sweep_shared.yaml --out experiments/results/sweep_shared --jobs 2
# (add --address local|auto|HOST:PORT for Ray). Folders are relative to this file.
assemblies:
  - {source: ../../shared/assemblies/fabrica/beam, units: cm}
  - {source: ../../shared/assemblies/fabrica/plumbers_block, units: cm}
  - {source: ../../shared/assemblies/fabrica/car, units: cm}
  - {source: ../../shared/assemblies/fabrica/cooling_manifold, units: cm}
workcells: [dual_panda, dual_ur5, dual_xarm]
seeds: [0]
commands: [plan]
cpus: 1
