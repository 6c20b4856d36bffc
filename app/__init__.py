"""The application: the ``pipeline`` command. The only package that knows every stage,
the simulator and the annotator; everything else is a library below it."""
