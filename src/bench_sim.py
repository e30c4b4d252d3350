"""Run trunk_system.bench_sim (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.bench_sim import main
raise SystemExit(main())
