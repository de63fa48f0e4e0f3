"""The rig operator's tool (`hil`): the one package allowed to import both sides.

plant_server and autopilot never import each other, so each deploys alone; the
offline simulator, the rehearsal launcher and the paper reproduction need both,
and live here.
"""
