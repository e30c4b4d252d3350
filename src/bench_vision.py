"""Run trunk_system.bench_vision (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.bench_vision import main
raise SystemExit(main())
