"""The application layer: everything with a user, a socket or a file (the ``rada`` command, the
browser console, the robot link, recordings and their review, studies off the loop). It imports
``controllers`` and ``rada_model``, never the other way (``docs/architecture.md``)."""
