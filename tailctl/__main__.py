from tailctl.cli import main

raise SystemExit(main())
