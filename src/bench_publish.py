"""Run trunk_system.bench_publish (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.bench_publish import main
raise SystemExit(main())
