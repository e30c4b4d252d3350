"""Run trunk_system.bench_loop (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.bench_loop import main
raise SystemExit(main())
