"""Run trunk_system.bench_controller (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.bench_controller import main
raise SystemExit(main())
