"""minigrid's BabyAIBot with its two hot paths rewritten, step for step the same bot.

Profiled under the look-ahead oracle (docs/BENCHMARKS.md), where bots plan every step of every copy's
remaining path, 79% of the time was the bot's own: its breadth-first search pops the head of a list by
slicing it (`queue = queue[1:]`: every pop copies the queue, quadratic in the cells searched), and its
`_process_obs` builds the agent's view grid by slicing and rotating (gen_obs_grid) and then marks the seen
cells one numpy vector at a time. Here the search walks the same queue with an index, and the seen cells
come from envs.babyai.view_cells, the image's own visibility sweep. Same cells expanded in the same order,
the same `bfs_step_counter` (which bounds a demonstration's budget), the same `vis_mask`, so the same
actions: tests/test_levels.py runs both bots side by side and compares them at every step.
"""

from __future__ import annotations

from minigrid.utils.baby_ai_bot import BabyAIBot

from .babyai import view_cells


class Bot(BabyAIBot):
    def _breadth_first_search(self, initial_states, accept_fn, ignore_blockers):
        """BabyAIBot._breadth_first_search: the same queue, read with an index instead of sliced."""
        self.bfs_counter += 1
        queue = [(state, None) for state in initial_states]
        grid = self.mission.unwrapped.grid
        width, height, cells = grid.width, grid.height, grid.grid
        vis_mask = self.vis_mask
        previous_pos = {}
        head = 0
        while head < len(queue):
            (i, j, di, dj), prev_pos = queue[head]
            head += 1
            if (i, j) in previous_pos:
                continue
            self.bfs_step_counter += 1
            assert 0 <= i < width and 0 <= j < height  # Grid.get's own checks
            cell = cells[j * width + i]
            previous_pos[(i, j)] = prev_pos
            if accept_fn((i, j), cell):
                path, pos = [], (i, j)
                while pos:
                    path.append(pos)
                    pos = previous_pos[pos]
                return path, (i, j), previous_pos
            if not vis_mask[i, j]:  # not seen: not expanded
                continue
            if cell:
                if cell.type == "wall":
                    continue
                if cell.type == "door":
                    if not cell.is_open:
                        continue
                elif not ignore_blockers:
                    continue
            # cells reached without turning first
            for u, v in ((di, dj), (dj, di), (-dj, -di), (-di, -dj)):
                queue.append(((i + u, j + v, u, v), (i, j)))
        return None, None, previous_pos

    def _process_obs(self):
        """BabyAIBot._process_obs: every cell the agent sees now is marked seen."""
        _, seen, ((tx, ty), (rx, ry), (dx, dy)) = view_cells(self.mission.unwrapped)
        width, height = self.vis_mask.shape
        xs, ys = [], []
        for i, column in enumerate(seen):
            for j, visible in enumerate(column):
                if visible:
                    x, y = tx + rx * i - dx * j, ty + ry * i - dy * j
                    if 0 <= x < width and 0 <= y < height:
                        xs.append(x)
                        ys.append(y)
        self.vis_mask[xs, ys] = True
