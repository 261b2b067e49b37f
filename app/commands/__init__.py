"""The ``rada`` commands whose work is not one wing's: each module is one command, with its flags
(``add_arguments``) and its run (``run(args) -> int``); ``reports`` is the text they print.
The other commands live beside their work (``app.review``, ``app.robot``, ``app.studies``);
``app.cli`` assembles them all."""
