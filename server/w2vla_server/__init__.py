"""w2vla_server: the engine, session store and transports around one W2-VLA model (`w2vla-serve`).

Imports torch and w2vla_core; the robot never installs it. Filled in by the server issue.
"""
