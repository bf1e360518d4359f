"""Tools built on the library and the plugin: the main job, the probe and attention CLIs, LIBERO's setup.

Tools may import everything; nothing in `lerobot_vla_ext` outside this package imports them (a test walks
the imports).
"""
