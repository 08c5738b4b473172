site_name: sidiff
site_description: Force-domain diffusion policies for search and high-precision insertion (SI-Diff) in Newton
docs_dir: docs
site_dir: site
strict: true
nav:
  - Quickstart: index.md
  - Frames, signs and observations: frames.md
  - Physics: physics.md
  - Shapes (adding a peg): shapes.md
  - PegInHoleEnv and TorchRL collectors: env.md
  - Teachers and collection: teachers.md
  - Policy, training, checkpoints: policy.md
  - Evaluation protocol: evaluation.md
  - The FORGE-style RL baseline: forge.md
  - Scaling out (workers, DDP): distributed.md
  - Playback in Rerun: playback.md
  - Benchmarks: benchmarks.md
  - Results and calibration notes: results.md
