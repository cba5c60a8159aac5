"""The manual-driving input layer (pure key -> action mapping, event tracking, gamepad) and the window."""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import pygame
import pytest

from fusiondrive.envs.manual import (
    BRAKE,
    BRAKE_RATE,
    GAMEPAD_DEADZONE,
    HUD_PX,
    MAP_PX,
    ROUTE_BAR,
    ROUTE_BAR_EMPTY,
    ROUTE_BAR_RECT,
    STEER_LEFT,
    STEER_RATE,
    STEER_RETURN_RATE,
    STEER_RIGHT,
    THROTTLE,
    THROTTLE_RATE,
    VIEW_SCALING,
    Controls,
    DriveWindow,
    Hud,
    ManualInput,
    controls_from_gamepad,
    controls_from_keys,
    next_action,
    world_to_view,
)


def test_keys_map_to_wanted_controls() -> None:
    assert controls_from_keys(set()) == Controls(0.0, 0.0)
    assert controls_from_keys({STEER_LEFT, THROTTLE}) == Controls(1.0, 1.0)  # + steering is left
    assert controls_from_keys({STEER_RIGHT}) == Controls(-1.0, 0.0)
    assert controls_from_keys({STEER_LEFT, STEER_RIGHT}).steering == 0.0
    assert controls_from_keys({THROTTLE, BRAKE}).throttle == -1.0  # brake wins
    assert not controls_from_keys(set()).active and controls_from_keys({BRAKE}).active


def fold(held_per_step: list[set[str]]) -> np.ndarray:
    action = np.zeros(2, np.float32)
    out = []
    for held in held_per_step:
        action = next_action(action, controls_from_keys(held))
        out.append(action)
    return np.array(out)


def test_throttle_and_brake_ramp_and_release_coasts() -> None:
    actions = fold([{THROTTLE}] * 6 + [set()] + [{BRAKE}] * 3)
    expected_throttle = [min(1.0, THROTTLE_RATE * (k + 1)) for k in range(6)]
    np.testing.assert_allclose(actions[:6, 1], expected_throttle)
    assert actions[6, 1] == 0.0  # releasing the pedal coasts at once
    np.testing.assert_allclose(actions[7:, 1], [max(-1.0, -BRAKE_RATE * (k + 1)) for k in range(3)])
    assert (actions[:, 0] == 0).all()
    assert actions.dtype == np.float32


def test_steering_ramps_to_full_lock_and_returns_faster() -> None:
    actions = fold([{STEER_LEFT}] * 10 + [set()] * 2 + [{STEER_RIGHT}])
    steering = actions[:, 0]
    np.testing.assert_allclose(steering[:3], [STEER_RATE, 2 * STEER_RATE, 3 * STEER_RATE], rtol=1e-6)
    assert steering[9] == pytest.approx(1.0) and steering.max() <= 1.0
    assert steering[10] == pytest.approx(1.0 - STEER_RETURN_RATE)
    # The other direction pulls back at the return rate until the wheel crosses the centre.
    assert steering[12] == pytest.approx(steering[11] - STEER_RETURN_RATE)


def test_gamepad_stick_is_analog_with_a_dead_zone() -> None:
    assert controls_from_gamepad(0.05, -0.05) is None  # resting stick: the keyboard drives
    pad = controls_from_gamepad(0.5, -1.0)  # right and forward
    assert pad == Controls(-0.5, 1.0, analog=True)
    assert controls_from_gamepad(GAMEPAD_DEADZONE / 2, 0.8) == Controls(0.0, -0.8, analog=True)
    # Analog controls are applied as they are, whatever the previous action was.
    np.testing.assert_array_equal(next_action((1.0, -1.0), pad), np.array([-0.5, 1.0], np.float32))


def test_the_view_puts_the_car_in_the_middle_pointing_up() -> None:
    centre = MAP_PX / 2
    metres = 10 * VIEW_SCALING
    ego = (100.0, -20.0)
    east, north = (110.0, -20.0), (100.0, -10.0)
    # Heading east (0): east is ahead (up), north is to the left.
    np.testing.assert_allclose(
        world_to_view(np.array([ego, east, north]), ego, 0.0),
        [[centre, centre], [centre, centre - metres], [centre - metres, centre]],
        atol=1e-9,
    )
    # Heading north: north is ahead, east is to the right.
    np.testing.assert_allclose(
        world_to_view(np.array([north, east]), ego, np.pi / 2),
        [[centre, centre - metres], [centre + metres, centre]],
        atol=1e-9,
    )


@pytest.fixture()
def display():
    pygame.display.init()
    yield
    pygame.display.quit()


def test_manual_input_tracks_held_keys_from_the_pygame_queue(display) -> None:
    pygame.display.set_mode((8, 8))
    source = ManualInput()  # reads pygame.event.get, like the real command
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_UP))
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_a))
    assert source.poll() == Controls(1.0, 1.0)
    assert source.poll() == Controls(1.0, 1.0)  # still held: no new events
    pygame.event.post(pygame.event.Event(pygame.KEYUP, key=pygame.K_a))
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_x))  # unbound: ignored
    assert source.poll() == Controls(0.0, 1.0)
    pygame.event.post(pygame.event.Event(pygame.WINDOWFOCUSLOST))
    assert source.poll() == Controls(0.0, 0.0)  # key-ups will go elsewhere: release everything
    assert not source.quit_requested
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE))
    source.poll()
    assert source.quit_requested


class FakePad:
    def __init__(self, axes: dict[int, float]):
        self.axes = axes

    def get_axis(self, axis: int) -> float:
        return self.axes.get(axis, 0.0)


def test_gamepad_overrides_keys_only_while_moved() -> None:
    pad = FakePad({0: 0.0, 1: 0.0})
    events: list = []
    source = ManualInput(lambda: [events.pop()] if events else [], gamepad=pad)
    events.append(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_w))
    assert source.poll() == Controls(0.0, 1.0)
    pad.axes[1] = 0.6  # stick pulled back: brake 0.6
    assert source.poll() == Controls(0.0, -0.6, analog=True)


def test_window_draws_frame_and_hud(display) -> None:
    window = DriveWindow()
    frame = np.zeros((400, 400, 3), np.uint8)
    frame[:, :200] = (255, 0, 0)  # left half red: the frame is (rows, columns, rgb)
    hud = Hud(45.0, 40.0, 0.3, "straight", 0.5, 60.0, 1, 3, "alice")
    route = np.array([[MAP_PX / 2, MAP_PX / 2], [MAP_PX / 2, 40.0]])  # straight ahead, goal near the top
    window.draw(frame, hud, banner=None, route_px=route)
    assert window.surface.get_size() == (MAP_PX, MAP_PX + HUD_PX)
    assert window.surface.get_at((10, MAP_PX // 2))[:3] == (255, 0, 0)
    assert window.surface.get_at((MAP_PX - 10, MAP_PX // 2))[:3] == (0, 0, 0)
    on_route = window.surface.get_at((MAP_PX // 2, MAP_PX // 4))[:3]
    assert on_route[2] > 0 and on_route != (255, 0, 0)  # the translucent blue route over the red frame
    # The route bar is filled to the route completion (0.5).
    x, y, width, height = ROUTE_BAR_RECT
    assert window.surface.get_at((x + width // 4, y + height // 2))[:3] == ROUTE_BAR
    assert window.surface.get_at((x + 3 * width // 4, y + height // 2))[:3] == ROUTE_BAR_EMPTY
    window.close()
