"""The one adapter that reaches past pymunk's public API does exactly what pymunk's setters do."""

from __future__ import annotations

import pymunk

from unn.envs.physics import ChipmunkSetters


def _link(space: pymunk.Space, x: float) -> tuple[pymunk.Body, pymunk.SimpleMotor]:
    """A segment body (its centre of gravity off its origin) on a motor to the static body."""
    body = pymunk.Body()
    shape = pymunk.Segment(body, (0.0, 0.0), (0.5, 0.0), 0.03)
    shape.mass = 0.7
    body.position = (x, 0.0)
    motor = pymunk.SimpleMotor(space.static_body, body, 0.0)
    space.add(body, shape, pymunk.PivotJoint(space.static_body, body, (x, 0.0)), motor)
    return body, motor


def _state(body: pymunk.Body) -> tuple:
    return (*body.position, *body.velocity, body.angle, body.angular_velocity)


def test_chipmunk_setters_equal_pymunk_s_setters_to_the_bit():
    # Two identical links in two spaces: one set through the adapter, one through pymunk's properties.
    spaces = [pymunk.Space(), pymunk.Space()]
    (ours, our_motor), (theirs, their_motor) = (_link(space, 3.0) for space in spaces)
    setters = ChipmunkSetters([our_motor], [[ours]])
    setters.place(0, 0, (3.25, -0.5), (0.3, -0.4), 0.7, -1.1)
    theirs.angle = 0.7  # angle first: Chipmunk turns a body about its centre of gravity
    theirs.position, theirs.velocity, theirs.angular_velocity = (3.25, -0.5), (0.3, -0.4), -1.1
    assert _state(ours) == _state(theirs) == (3.25, -0.5, 0.3, -0.4, 0.7, -1.1)
    setters.set_motor_rates([2.5])
    their_motor.rate = 2.5
    assert our_motor.rate == their_motor.rate == 2.5
    for rate in (2.5, -1.0, -1.0):  # unchanged rates are skipped, changed ones written
        setters.set_motor_rates([rate])
        their_motor.rate = rate
        for space in spaces:
            space.step(0.005)
        assert our_motor.rate == rate and _state(ours) == _state(theirs)
