"""``python -m fallmace <command>``: the same as the ``fallmace`` command (``fallmace.apps.main``)."""

from fallmace.apps.main import main

main()
