"""What a user runs: the command line (:mod:`.cli`, ``python -m jaxhand``), the demo on the default scene or
on files (:mod:`.demo`), the report it writes (:mod:`.report`) and the evaluation over many rendered scenes
(:mod:`.evaluation`). The top room: nothing in jaxhand imports it.
"""
