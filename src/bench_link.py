"""Run trunk_system.bench_link (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.bench_link import main
raise SystemExit(main())
