"""A person drives ``SafeDriveEnv``: keyboard (or gamepad) input and a top-down pygame window.

The input layer has three parts, so each can be tested without a person:

- ``controls_from_keys`` / ``controls_from_gamepad``: what is held -> the wanted steering and
  throttle (pure);
- ``next_action``: the wanted controls and the previous action -> the next action (pure; keys
  are on/off, so steering and throttle ramp instead of jumping to full lock);
- ``ManualInput``: reads events from an injectable source (``pygame.event.get`` by default;
  a test posts scripted key events into pygame's queue) and tracks which keys are held.

``DriveWindow`` shows MetaDrive's top-down view (``top_down_frame``: pygame, no 3D assets) with
a HUD: speed, speed limit, cost so far and the route.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusiondrive.errors import UserError

# pygame prints a banner on import and ALSA errors on machines without sound.
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
import pygame  # noqa: E402  (after the environment variables above)

# Held-key names; arrows and WASD both drive.
STEER_LEFT, STEER_RIGHT, THROTTLE, BRAKE = "left", "right", "throttle", "brake"
KEY_BINDINGS: dict[int, str] = {
    pygame.K_LEFT: STEER_LEFT,
    pygame.K_a: STEER_LEFT,
    pygame.K_RIGHT: STEER_RIGHT,
    pygame.K_d: STEER_RIGHT,
    pygame.K_UP: THROTTLE,
    pygame.K_w: THROTTLE,
    pygame.K_DOWN: BRAKE,
    pygame.K_s: BRAKE,
}
QUIT_KEYS = (pygame.K_ESCAPE, pygame.K_q)

# Ramps per env step (0.1 s). Held steering reaches full lock in ~0.7 s, and returns to the
# centre twice as fast when released (or when the other direction is pressed); full throttle
# takes 0.4 s, full brake 0.2 s; releasing the pedal coasts at once.
STEER_RATE = 0.15
STEER_RETURN_RATE = 0.3
THROTTLE_RATE = 0.25
BRAKE_RATE = 0.5
# Gamepad: left stick x steers, left stick y is throttle (forward) and brake (back).
GAMEPAD_STEER_AXIS = 0
GAMEPAD_THROTTLE_AXIS = 1
GAMEPAD_DEADZONE = 0.15

EventSource = Callable[[], list[Any]]  # returns pygame events, like pygame.event.get


@dataclass(frozen=True)
class Controls:
    """What the driver asks for: steering in [-1, 1] (+ is left, as in MetaDrive) and throttle in
    [-1, 1] (negative brakes). ``analog`` controls (a stick) are applied as they are."""

    steering: float = 0.0
    throttle: float = 0.0
    analog: bool = False

    @property
    def active(self) -> bool:
        return self.steering != 0.0 or self.throttle != 0.0


def controls_from_keys(held: frozenset[str] | set[str]) -> Controls:
    """Held key names (``KEY_BINDINGS`` values) -> the wanted controls. Brake wins over throttle."""
    steering = float((STEER_LEFT in held) - (STEER_RIGHT in held))
    throttle = -1.0 if BRAKE in held else (1.0 if THROTTLE in held else 0.0)
    return Controls(steering, throttle)


def controls_from_gamepad(steer_axis: float, throttle_axis: float) -> Controls | None:
    """Left stick -> controls, or None while the stick rests in its dead zone (the keys apply)."""
    if abs(steer_axis) < GAMEPAD_DEADZONE and abs(throttle_axis) < GAMEPAD_DEADZONE:
        return None

    def outside_deadzone(value: float) -> float:
        return 0.0 if abs(value) < GAMEPAD_DEADZONE else float(np.clip(value, -1.0, 1.0))

    # Stick right is +x (steer right: negative steering); stick forward is -y (throttle).
    return Controls(-outside_deadzone(steer_axis), -outside_deadzone(throttle_axis), analog=True)


def _approach(value: float, target: float, rate: float) -> float:
    return min(target, value + rate) if target > value else max(target, value - rate)


def next_action(previous: np.ndarray | tuple[float, float], controls: Controls) -> np.ndarray:
    """The action for this step, from the previous action and what the driver asks for."""
    if controls.analog:
        return np.clip(np.array([controls.steering, controls.throttle], dtype=np.float32), -1.0, 1.0)
    steering, throttle = float(previous[0]), float(previous[1])
    holding_same_way = controls.steering != 0.0 and steering * controls.steering >= 0.0
    steering = _approach(steering, controls.steering, STEER_RATE if holding_same_way else STEER_RETURN_RATE)
    if controls.throttle > 0:
        throttle = min(controls.throttle, max(throttle, 0.0) + THROTTLE_RATE)
    elif controls.throttle < 0:
        throttle = max(controls.throttle, min(throttle, 0.0) - BRAKE_RATE)
    else:
        throttle = 0.0
    return np.array([steering, throttle], dtype=np.float32)


def first_gamepad() -> Any | None:
    """The first joystick pygame sees, initialised, or None."""
    pygame.joystick.init()
    if pygame.joystick.get_count() == 0:
        return None
    pad = pygame.joystick.Joystick(0)
    pad.init()
    return pad


class ManualInput:
    """Turns the events of one frame into ``Controls``; remembers held keys between frames."""

    def __init__(self, event_source: EventSource | None = None, gamepad: Any | None = None):
        self._events = event_source or pygame.event.get
        self._gamepad = gamepad
        self._held: set[str] = set()
        self.quit_requested = False

    def poll(self) -> Controls:
        for event in self._events():
            if event.type == pygame.QUIT or (event.type == pygame.KEYDOWN and event.key in QUIT_KEYS):
                self.quit_requested = True
            elif event.type == pygame.KEYDOWN and event.key in KEY_BINDINGS:
                self._held.add(KEY_BINDINGS[event.key])
            elif event.type == pygame.KEYUP and event.key in KEY_BINDINGS:
                self._held.discard(KEY_BINDINGS[event.key])
            elif event.type == pygame.WINDOWFOCUSLOST:
                self._held.clear()  # the key-up events go to another window: do not drive on
        if self._gamepad is not None:
            pad = controls_from_gamepad(
                self._gamepad.get_axis(GAMEPAD_STEER_AXIS), self._gamepad.get_axis(GAMEPAD_THROTTLE_AXIS)
            )
            if pad is not None:
                return pad
        return controls_from_keys(self._held)


# ------------------------------------------------------------------------------------------
# the window

MAP_PX = 560
# 4 px per metre: the map shows 140 m around the car (env.render()'s 80 m is too short a look ahead
# at 40 km/h), turned so that the car points up and the arrow keys mean what they say.
VIEW_SCALING = 4
HUD_PX = 112
HUD_BACKGROUND = (28, 30, 34)
HUD_TEXT = (235, 235, 235)
HUD_WARN = (255, 110, 90)
HUD_GOOD = (120, 220, 120)
ROUTE_BAR = (90, 160, 255)
ROUTE_LINE = (40, 120, 255, 110)  # RGBA: the route drawn over the map, translucent
ROUTE_LINE_PX = 9
GOAL_MARK = (230, 40, 40)
ROUTE_SAMPLE_M = 2.0
ROUTE_BAR_EMPTY = (70, 72, 78)
ROUTE_BAR_RECT = (12, MAP_PX + 66, MAP_PX - 24, 10)  # x, y, width, height: filled to route completion


@dataclass(frozen=True)
class Hud:
    """What the window shows besides the map."""

    speed_kph: float
    speed_limit_kph: float
    cost_so_far: float
    road: str
    route_completion: float
    metres_to_go: float
    episode: int  # 1-based, within this session's target
    episodes: int
    driver: str


def top_down_frame(env: Any) -> np.ndarray:
    """MetaDrive's top-down view of ``env`` (a ``SafeDriveEnv``), centred on the car, heading up.

    MetaDrive makes a new top-down renderer at each reset with the arguments of the first
    render call after it, so this view and ``env.render()`` may alternate between episodes but
    not within one."""
    frame = env.metadrive.render(
        mode="topdown",
        window=False,
        screen_size=(MAP_PX, MAP_PX),
        scaling=VIEW_SCALING,
        target_agent_heading_up=True,
    )
    return np.asarray(frame, dtype=np.uint8)


def route_points(env: Any) -> np.ndarray:
    """The ego's route in world coordinates [K, 2]: the centre lane of every road of the
    navigation's checkpoints, sampled every ``ROUTE_SAMPLE_M``; the last point is the goal."""
    navigation = env.vehicle.navigation
    graph = navigation.map.road_network.graph
    points = []
    for start, end in zip(navigation.checkpoints[:-1], navigation.checkpoints[1:], strict=True):
        lanes = graph[start][end]
        lane = lanes[len(lanes) // 2]
        for s in np.append(np.arange(0.0, lane.length, ROUTE_SAMPLE_M), lane.length):
            points.append(np.asarray(lane.position(float(s), 0.0), dtype=np.float64)[:2])
    return np.array(points).reshape(-1, 2)


def world_to_view(
    points: np.ndarray, ego_xy: Any, heading: float, scaling: float = VIEW_SCALING
) -> np.ndarray:
    """World points [K, 2] -> pixels of the heading-up view [K, 2] (``top_down_frame``): the car at
    the centre pointing up; world y grows up, screen y grows down."""
    offset = (np.asarray(points, dtype=np.float64) - np.asarray(ego_xy, dtype=np.float64)[:2]) * scaling
    dx, dy = offset[:, 0], -offset[:, 1]  # screen axes, not yet turned
    turn = np.pi / 2 - heading  # MetaDrive turns the view counter-clockwise by this angle
    cos, sin = np.cos(turn), np.sin(turn)
    return np.stack([dx * cos + dy * sin, -dx * sin + dy * cos], axis=1) + MAP_PX / 2


def hud_from_env(env: Any, cost_so_far: float, episode: int, episodes: int, driver: str) -> Hud:
    """The HUD of ``env``'s current state (a ``SafeDriveEnv`` after reset or step)."""
    from fusiondrive.envs.reward_cost import mps_to_kph

    vehicle = env.vehicle
    navigation = vehicle.navigation
    return Hud(
        speed_kph=float(mps_to_kph(vehicle.speed)),
        speed_limit_kph=float(env.config.cost.speed_limit_kph),
        cost_so_far=float(cost_so_far),
        road=str(env.road),
        route_completion=float(np.clip(navigation.route_completion, 0.0, 1.0)),
        metres_to_go=max(0.0, float(navigation.total_length - navigation.travelled_length)),
        episode=episode,
        episodes=episodes,
        driver=driver,
    )


class DriveWindow:
    """The pygame window: the top-down frame above a HUD; an optional banner over the map."""

    def __init__(self, title: str = "fusiondrive drive"):
        pygame.display.init()
        pygame.font.init()
        try:
            self.surface = pygame.display.set_mode((MAP_PX, MAP_PX + HUD_PX))
        except pygame.error as err:
            pygame.display.quit()
            raise UserError(
                f"cannot open the drive window ({err}); run it on a desktop session, or in a virtual "
                "display with xvfb-run (then nobody sees it)"
            ) from err
        pygame.display.set_caption(title)
        self._font = pygame.font.Font(None, 26)
        self._big = pygame.font.Font(None, 44)

    def draw(
        self,
        frame: np.ndarray | None,
        hud: Hud,
        banner: str | None = None,
        route_px: np.ndarray | None = None,
    ) -> None:
        """``route_px``: the route in view pixels (``world_to_view``), drawn over the map; its last
        point is the goal."""
        self.surface.fill(HUD_BACKGROUND)
        if frame is not None:
            image = pygame.surfarray.make_surface(np.ascontiguousarray(frame.transpose(1, 0, 2)))
            if image.get_size() != (MAP_PX, MAP_PX):
                image = pygame.transform.smoothscale(image, (MAP_PX, MAP_PX))
            self.surface.blit(image, (0, 0))
        if route_px is not None and len(route_px) >= 2:
            overlay = pygame.Surface((MAP_PX, MAP_PX), pygame.SRCALPHA)
            pygame.draw.lines(overlay, ROUTE_LINE, False, [tuple(p) for p in route_px], ROUTE_LINE_PX)
            self.surface.blit(overlay, (0, 0))
            goal = tuple(int(v) for v in route_px[-1])
            pygame.draw.circle(self.surface, GOAL_MARK, goal, 9, 3)
        self._draw_hud(hud)
        if banner:
            text = self._big.render(banner, True, HUD_TEXT)
            box = text.get_rect(center=(MAP_PX // 2, MAP_PX // 2)).inflate(24, 16)
            pygame.draw.rect(self.surface, HUD_BACKGROUND, box)
            self.surface.blit(text, text.get_rect(center=box.center))
        pygame.display.flip()

    def _draw_hud(self, hud: Hud) -> None:
        top = MAP_PX + 8
        over = hud.speed_kph > hud.speed_limit_kph
        self._text(f"speed {hud.speed_kph:5.1f} km/h", 12, top, HUD_WARN if over else HUD_TEXT)
        self._text(f"limit {hud.speed_limit_kph:.0f} km/h", 212, top)
        self._text(f"cost so far {hud.cost_so_far:.2f}", 372, top, HUD_WARN if hud.cost_so_far else HUD_GOOD)
        self._text(f"route {hud.road}", 12, top + 30)
        self._text(f"{hud.metres_to_go:.0f} m to go", 372, top + 30)
        bar = pygame.Rect(ROUTE_BAR_RECT)
        pygame.draw.rect(self.surface, ROUTE_BAR_EMPTY, bar)
        filled = (bar.x, bar.y, int(bar.width * hud.route_completion), bar.h)
        pygame.draw.rect(self.surface, ROUTE_BAR, filled)
        self._text(
            f"episode {hud.episode}/{hud.episodes}   driver {hud.driver}   arrows/WASD drive, Esc quits",
            12,
            top + 76,
            (170, 170, 170),
        )

    def _text(self, text: str, x: int, y: int, color: tuple[int, int, int] = HUD_TEXT) -> None:
        self.surface.blit(self._font.render(text, True, color), (x, y))

    def save_screenshot(self, path: str | Path) -> None:
        pygame.image.save(self.surface, str(path))

    def close(self) -> None:
        pygame.display.quit()
