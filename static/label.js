// The /label page: two clips in lockstep, four answers, the next pair preloaded while the
// trainer watches, and every answer stored (2xx) before the next pair is shown.
//
// Hooks for browser tests: document.body.dataset.state is "waiting" | "showing" (a new pair
// on screen, answers not taken yet) | "ready" | "saving"; #label-app carries data-task-id
// (the task on screen, "" when none) and data-frame.
'use strict';

(function () {
  const API = '/api/v1';
  const POLL_MS = 2000;
  // After a connection failure: 2 s, doubling to 15 s (or the server's Retry-After).
  const TROUBLE_MAX_MS = 15000;
  // Answers are taken only this long after a pair appears: the second click of a
  // double-click (or a second tap) must not answer a pair nobody has seen.
  const MIN_VIEW_MS = 400;
  // A pair whose clips have not loaded by then is given up (skipped), like one that failed.
  const LOAD_TIMEOUT_MS = 15000;
  // The server takes at most this many ids in `exclude`, and response_ms up to an hour.
  const MAX_EXCLUDE = 20;
  const MAX_RESPONSE_MS = 3600000;
  // How often to look again once the server said no pair will come.
  const CLOSED_POLL_MS = 15000;
  const RETRY_MIN_MS = 500;
  const RETRY_MAX_MS = 15000;
  const PENDING_KEY = 'clicker.pendingLabel';
  const KEY_CHOICES = { ArrowLeft: 'left', ArrowRight: 'right', ArrowUp: 'equal', ArrowDown: 'cant_tell' };

  const app = document.getElementById('label-app');
  if (!app || typeof ClipPlayer === 'undefined') return;
  const el = {
    left: document.getElementById('clip-left'),
    right: document.getElementById('clip-right'),
    pair: app.querySelector('.pair'),
    prompt: document.getElementById('prompt'),
    waiting: document.getElementById('waiting'),
    saving: document.getElementById('saving'),
    error: document.getElementById('error'),
    count: document.getElementById('count'),
    frame: document.getElementById('frame'),
    pause: document.getElementById('pause'),
    speed: document.getElementById('speed'),
    choices: Array.from(app.querySelectorAll('[data-choice]')),
    skip: document.getElementById('skip'),
    controls: Array.from(app.querySelectorAll('[data-control]')),
  };

  let state = null;
  let current = null; // {task, clock, shownAt}
  let next = null; // {task, ready: Promise<boolean>} — fetched and preloading
  let prefetching = null; // Promise while a prefetch request is in flight
  let closed = false; // the server said no pair will come
  let refocus = null; // the button to focus again once the next pair takes answers
  let waitingWhy = null; // the server said why none comes for a while (a paused experiment)
  const waitingText = el.waiting.textContent;
  let prefetchTimer = null;
  let speed = 1; // kept from pair to pair
  // The experiment this page labels for ("" = any), and the trainer's quota in it.
  const experiment = app.dataset.experiment || '';
  // This tab's id for itself, kept across reloads (sessionStorage is per tab): the server
  // hands a pair this trainer holds only to the tab holding it, so two tabs of one
  // participant are not shown the same pair.
  const TAB = (() => {
    try {
      let id = sessionStorage.getItem('clicker-tab');
      if (!id) {
        id = randomKey();
        sessionStorage.setItem('clicker-tab', id);
      }
      return id;
    } catch (_) {
      return randomKey(); // storage blocked: a tab of its own until it reloads
    }
  })();
  const quota = app.dataset.quota ? Number(app.dataset.quota) : null;
  // Tasks whose clips did not load on this page: skipped, and never asked for again here.
  const failed = new Set();
  const LOAD_ERROR = 'Could not load the clips; trying the next pair.';

  const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
  // Rejects if `promise` has not settled within `ms`.
  const withTimeout = (promise, ms) =>
    new Promise((resolve, reject) => {
      const timer = setTimeout(() => reject(new Error('timed out loading the clips')), ms);
      promise.then(
        (value) => {
          clearTimeout(timer);
          resolve(value);
        },
        (error) => {
          clearTimeout(timer);
          reject(error);
        },
      );
    });
  // A retry's wait, cut short when the browser says the network is back.
  const retryPause = (ms) =>
    new Promise((resolve) => {
      const done = () => {
        clearTimeout(timer);
        window.removeEventListener('online', done);
        resolve();
      };
      const timer = setTimeout(done, ms);
      window.addEventListener('online', done);
    });

  function setState(value) {
    state = value;
    document.body.dataset.state = value;
    const inputOff = value !== 'ready';
    // A keyboard user's focused button that is about to be disabled (Skip, Pause while
    // the next pair loads) would drop the focus past the end of the page: it comes back.
    const had = document.activeElement;
    const buttons = [...el.choices, ...el.controls, el.skip].filter(Boolean);
    if (inputOff && had && buttons.includes(had) && had.matches(':focus-visible')) refocus = had;
    for (const button of el.choices) button.disabled = inputOff;
    if (el.skip) el.skip.disabled = inputOff;
    for (const button of el.controls) button.disabled = value === 'waiting';
    if (value === 'ready' && refocus) {
      const again = refocus;
      refocus = null;
      const lost = !document.activeElement || document.activeElement === document.body;
      if (lost && !again.disabled) again.focus();
    }
    el.saving.hidden = value !== 'saving';
    el.waiting.hidden = value !== 'waiting';
    el.pair.classList.toggle('is-empty', current === null);
  }

  function showError(message) {
    el.error.textContent = message || '';
    el.error.hidden = !message;
  }

  function showCount(n) {
    if (typeof n === 'number') {
      el.count.textContent = quota ? n + ' of ' + quota + ' done' : n + ' labelled';
      el.count.hidden = false;
    }
  }

  // The quota is met: the completion page has the code.
  function finish(url) {
    clearTask();
    setState('saving');
    el.saving.textContent = 'All done — opening your completion code…';
    window.location.assign(url);
  }

  // ---- talking to the server -------------------------------------------------------

  const { HttpError, errorFrom, sentence, timeoutSignal } = ClipPlayer.http;

  // `ids` (tasks on this page) and, as far as the server's limit allows, the latest ones
  // whose clips failed to load.
  function excludeList(ids) {
    const own = ids.filter((id) => id !== null && id !== undefined);
    const room = Math.max(0, MAX_EXCLUDE - own.length);
    const broken = [...failed].filter((id) => !own.includes(id));
    return own.concat(room ? broken.slice(-room) : []);
  }

  // The next task, or null when none is available yet (204). Excludes tasks on this page
  // and those that failed to load.
  async function fetchTask(exclude) {
    const ids = excludeList(exclude);
    const params = new URLSearchParams();
    if (experiment) params.set('experiment', experiment);
    if (ids.length) params.set('exclude', ids.join(','));
    params.set('tab', TAB);
    const query = params.toString() ? '?' + params.toString() : '';
    const response = await fetch(API + '/tasks/next' + query, {
      signal: timeoutSignal(),
      credentials: 'same-origin',
      headers: { Accept: 'application/json' },
      cache: 'no-store',
    });
    if (response.status === 204) {
      const done = response.headers.get('x-clicker-done');
      if (done && done.startsWith('/')) {
        finish(done);
        return new Promise(() => {}); // the page is leaving
      }
      // Why the wait lasts, if it is known to (the experiment is paused).
      waitingWhy = response.headers.get('x-clicker-waiting');
      return null;
    }
    waitingWhy = null;
    if (!response.ok) throw await errorFrom(response);
    const task = await response.json();
    if (!task || !Array.isArray(task.clips) || task.clips.length < 2) {
      throw new HttpError(500, 'bad_task', 'The server sent a task without two clips.');
    }
    if (failed.has(task.id)) {
      // More failed tasks than `exclude` holds: pass on it again, and wait as for a 204.
      giveUp(task);
      return null;
    }
    return task;
  }

  // A pair whose clips did not load: pass it back (the server hands it to others first)
  // and never ask for it again on this page. Fire and forget: a lost skip only means the
  // lease runs out by itself.
  function giveUp(task) {
    failed.add(task.id);
    fetch(API + '/tasks/' + encodeURIComponent(task.id) + '/skip', {
      method: 'POST',
      credentials: 'same-origin',
      headers: { Accept: 'application/json' },
    }).catch(() => {});
  }

  function preload(task) {
    return Promise.all(task.clips.slice(0, 2).map((clip) => ClipPlayer.preload(clip))).then(
      () => true,
      () => false,
    );
  }

  function transient(error) {
    // Network failures, timeouts, rate limits and server errors are worth retrying.
    return !(error instanceof HttpError) || error.status >= 500 || error.status === 408 || error.status === 429;
  }

  // How long the server asked us to wait (Retry-After, on a 429 or 503), in ms; 0 if it did not.
  function retryAfterMs(error) {
    const seconds = error instanceof HttpError ? error.retryAfter : 0;
    return seconds > 0 ? Math.min(seconds * 1000, 60000) : 0;
  }

  function randomKey() {
    if (window.crypto && typeof window.crypto.randomUUID === 'function') return window.crypto.randomUUID();
    return Date.now().toString(36) + '-' + Math.random().toString(36).slice(2);
  }

  function remember(answer) {
    try {
      if (answer) localStorage.setItem(PENDING_KEY, JSON.stringify(answer));
      else localStorage.removeItem(PENDING_KEY);
    } catch (_) {
      // Storage may be unavailable (private mode); the in-page retry still holds the answer.
    }
  }

  function pendingAnswer() {
    try {
      const answer = JSON.parse(localStorage.getItem(PENDING_KEY) || 'null');
      return answer && answer.taskId && answer.choice ? answer : null;
    } catch (_) {
      return null;
    }
  }

  // Stores one answer, retrying transient failures with backoff until the server has it.
  // Resolves with the server's JSON, or rejects with a non-transient HttpError (4xx).
  async function submit(answer) {
    remember(answer);
    el.saving.textContent = 'saving…';
    let delay = RETRY_MIN_MS;
    for (let attempt = 1; ; attempt++) {
      try {
        const response = await fetch(API + '/tasks/' + encodeURIComponent(answer.taskId) + '/label', {
          signal: timeoutSignal(),
          method: 'POST',
          credentials: 'same-origin',
          headers: {
            'Content-Type': 'application/json',
            Accept: 'application/json',
            'Idempotency-Key': answer.key,
          },
          body: JSON.stringify({
            choice: answer.choice,
            response_ms: answer.responseMs,
            // How the pair was played (an answer kept from an older page has neither).
            paused_ms: answer.pausedMs,
            slowest_speed: answer.slowestSpeed,
          }),
        });
        if (response.ok) {
          remember(null);
          return response.json().catch(() => ({}));
        }
        const error = await errorFrom(response);
        // A retry after a lost response may find the answer already stored (a 409 for
        // another reason, e.g. the study paused meanwhile, is not that).
        if (attempt > 1 && error.code === 'already_labelled') {
          remember(null);
          return {};
        }
        throw error;
      } catch (error) {
        if (!transient(error)) {
          // Refused as cross-origin, the server is set up wrongly behind its proxy: the
          // answer stays on this device and goes with the page's next load once fixed.
          if (error.code !== 'cross_origin') remember(null);
          throw error;
        }
        el.saving.textContent = 'saving… (connection trouble, retrying)';
        await retryPause(delay);
        delay = Math.min(delay * 2, RETRY_MAX_MS);
      }
    }
  }

  // ---- showing tasks ------------------------------------------------------------------

  function excluded() {
    return [current && current.task.id, next && next.task.id];
  }

  // Fetches the task after the current one and loads its clips, in the background.
  function prefetch() {
    if (next || prefetching) return;
    clearTimeout(prefetchTimer);
    prefetching = fetchTask(excluded())
      .then((task) => {
        if (task && (!current || task.id !== current.task.id)) {
          next = { task, ready: preload(task) };
        } else if (current) {
          prefetchTimer = setTimeout(prefetch, POLL_MS);
        }
      })
      .catch((error) => {
        if (current) prefetchTimer = setTimeout(prefetch, Math.max(POLL_MS * 2, retryAfterMs(error)));
      })
      .finally(() => {
        prefetching = null;
      });
  }

  function clearTask() {
    if (current) current.clock.stop();
    current = null;
    app.dataset.taskId = '';
    app.dataset.frame = '';
    if (el.frame) el.frame.textContent = '';
  }

  async function show(task) {
    const players = [new ClipPlayer(el.left, task.clips[0]), new ClipPlayer(el.right, task.clips[1])];
    try {
      await withTimeout(Promise.all(players.map((p) => p.load())), LOAD_TIMEOUT_MS);
    } catch (error) {
      // A clip still loading must not draw over the next pair's canvas when it arrives.
      for (const p of players) p.dispose();
      throw error;
    }
    const clock = new Lockstep(players, {
      onFrame: (frame) => {
        app.dataset.frame = String(frame);
        if (el.frame) el.frame.textContent = 'frame ' + (frame + 1) + ' / ' + clock.frames;
      },
    });
    clock.setSpeed(speed);
    // How the trainer plays this pair, sent with the answer: time paused (or stepped frame
    // by frame) and the slowest speed used.
    current = { task, clock, shownAt: 0, pausedMs: 0, pausedSince: null, slowest: speed };
    el.prompt.textContent = task.prompt || 'Which clip is better?';
    app.dataset.taskId = String(task.id);
    clock.start();
    el.pause.textContent = 'Pause';
    el.speed.textContent = clock.speed + '×';
    el.speed.setAttribute('aria-label', clock.speed + '× speed');
    current.shownAt = performance.now();
    if (el.error.textContent === LOAD_ERROR) showError('');
    // Answers (and Skip) wait MIN_VIEW_MS: a double-click's second click finds them disabled.
    setState('showing');
    const shown = current;
    setTimeout(() => {
      if (current === shown && state === 'showing') setState('ready');
    }, MIN_VIEW_MS);
    prefetch();
  }

  // Shows the preloaded pair if there is one, else asks the server until a task comes.
  async function advance() {
    clearTask();
    setState('waiting');
    let trouble = 0; // the wait after the last connection failure (0: none)
    for (;;) {
      let task = null;
      let wait = POLL_MS;
      if (next) {
        const candidate = next;
        next = null;
        // Its clips have been loading since the prefetch; give them LOAD_TIMEOUT_MS more.
        const ready = await withTimeout(candidate.ready, LOAD_TIMEOUT_MS).catch(() => false);
        if (ready) task = candidate.task;
        else {
          giveUp(candidate.task);
          showError(LOAD_ERROR);
        }
      }
      if (!task) {
        if (prefetching) await prefetching;
        if (next) continue;
        try {
          task = await fetchTask([]);
          closed = false;
          trouble = 0;
          el.waiting.textContent = waitingWhy ? sentence(waitingWhy) + '…' : waitingText;
        } catch (error) {
          if (error instanceof HttpError && error.status === 409) {
            // No pair will come (the experiment finished or has all its labels). A study's
            // participant goes to /done, which gives the code for the work done or says
            // what to do; anyone else is told where the page waits, which looks again now
            // and then.
            if (quota && experiment) {
              finish('/done?experiment=' + encodeURIComponent(experiment));
              return;
            }
            closed = true;
            el.waiting.textContent = error.message;
          } else if (!transient(error)) {
            showError(error.message);
            if (error.status === 401 || error.status === 403) return;
          } else {
            // Offline, a server error or a rate limit: say so, and back off.
            el.waiting.textContent = 'Connection trouble — retrying…';
            trouble = Math.min(trouble ? trouble * 2 : POLL_MS, TROUBLE_MAX_MS);
            wait = Math.max(trouble, retryAfterMs(error));
          }
        }
      }
      if (task) {
        try {
          await show(task);
          return;
        } catch (error) {
          giveUp(task);
          showError(LOAD_ERROR);
        }
      }
      if (closed) await sleep(CLOSED_POLL_MS);
      else if (trouble) await retryPause(wait);
      else await sleep(wait);
    }
  }

  async function answer(choice, byKeyboard) {
    if (state !== 'ready' || !current) return;
    // The server refuses more than an hour; a pair left open longer still counts.
    const responseMs = Math.min(MAX_RESPONSE_MS, Math.max(0, Math.round(performance.now() - current.shownAt)));
    const pending = {
      taskId: current.task.id,
      choice,
      responseMs,
      // Part of the response time (each is rounded on its own, so held to it).
      pausedMs: Math.min(responseMs, pausedSoFar(current)),
      slowestSpeed: current.slowest,
      key: randomKey(),
    };
    // An answer button activated by keyboard gets the focus back on the next pair:
    // disabled while saving, it would leave a keyboard user at the top of the page. (Not
    // after a click: Space would then answer the next pair instead of pausing it.)
    const focused = byKeyboard ? el.choices.find((b) => b === document.activeElement) : null;
    setState('saving');
    showError('');
    try {
      const result = await submit(pending);
      const progress = result.progress;
      showCount(progress && quota ? progress.labels : result.labels_by_you);
      if (typeof result.done_url === 'string' && result.done_url.startsWith('/')) {
        finish(result.done_url);
        return;
      }
    } catch (error) {
      if (error.code === 'already_labelled') {
        // The same pair is open in another tab or window, which answered it first.
        showError('You already answered this pair (in another tab or window?) — here is the next one.');
      } else if (error.status === 409 && error.code === 'conflict') {
        // Its lease ran out while it was open here, and it may not be answered now (others
        // answered it, the study paused or filled up): the next step says which.
        showError('This pair no longer takes answers (it was open a long time) — moving on.');
      } else {
        showError(error.message);
      }
      if (error.status === 401 || error.status === 403) {
        clearTask();
        setState('waiting');
        el.waiting.hidden = true;
        return;
      }
    }
    refocus = focused;
    await advance();
  }

  // Passes on the pair on screen: the server hands it to others first, and back later.
  async function skip() {
    if (state !== 'ready' || !current) return;
    const taskId = current.task.id;
    setState('saving');
    showError('');
    try {
      await fetch(API + '/tasks/' + encodeURIComponent(taskId) + '/skip', {
        signal: timeoutSignal(),
        method: 'POST',
        credentials: 'same-origin',
        headers: { Accept: 'application/json' },
      });
    } catch (_) {
      // A lost skip only means the lease runs out by itself.
    }
    await advance();
  }

  // ---- input ----------------------------------------------------------------------------

  // Time the pair on screen has stood paused so far.
  function pausedSoFar(shown) {
    return Math.round(shown.pausedMs + (shown.pausedSince === null ? 0 : performance.now() - shown.pausedSince));
  }

  function control(name) {
    if (!current) return;
    const clock = current.clock;
    const pausing = () => {
      if (current.pausedSince === null) current.pausedSince = performance.now();
    };
    if (name === 'pause') {
      const paused = clock.toggle();
      el.pause.textContent = paused ? 'Play' : 'Pause';
      if (paused) pausing();
      else {
        current.pausedMs = pausedSoFar(current);
        current.pausedSince = null;
      }
    } else if (name === 'back') {
      clock.step(-1);
      el.pause.textContent = 'Play';
      pausing();
    } else if (name === 'forward') {
      clock.step(1);
      el.pause.textContent = 'Play';
      pausing();
    } else if (name === 'speed') {
      speed = clock.cycleSpeed();
      el.speed.textContent = speed + '×';
      el.speed.setAttribute('aria-label', speed + '× speed');
      current.slowest = Math.min(current.slowest, speed);
    }
  }

  const letterKeyAllowed = ClipPlayer.letterKeys(document.getElementById('letter-keys'));
  document.addEventListener('keydown', (event) => {
    if (event.altKey || event.ctrlKey || event.metaKey) return;
    const target = event.target;
    if (target && (target.isContentEditable || /^(INPUT|TEXTAREA|SELECT)$/.test(target.tagName))) return;
    // Space and Enter on a button or link focused by keyboard are its own activation (a
    // keyboard or switch user's way to answer), not the page's pause; held, they do not
    // answer each new pair. A button focused by a mouse click (not :focus-visible) leaves
    // Space the pause.
    if ((event.key === ' ' || event.key === 'Enter') && target && /^(BUTTON|A)$/.test(target.tagName)
        && target.matches(':focus-visible')) {
      if (event.repeat) event.preventDefault();
      return;
    }
    if (!letterKeyAllowed(event.key)) return;
    const choice = KEY_CHOICES[event.key];
    if (choice) {
      event.preventDefault();
      if (!event.repeat) answer(choice);
      return;
    }
    if (event.key === 'k') {
      event.preventDefault();
      if (!event.repeat) skip();
      return;
    }
    const controls = { ' ': 'pause', ',': 'back', '.': 'forward', s: 'speed' };
    const name = controls[event.key];
    if (name) {
      event.preventDefault();
      // Holding , or . steps on frame by frame; a held space or s would flicker.
      if (!event.repeat || name === 'back' || name === 'forward') control(name);
    }
  });

  for (const button of el.choices) {
    // A click with no pointer (detail 0) is a keyboard's Space or Enter on the button.
    button.addEventListener('click', (event) => answer(button.dataset.choice, event.detail === 0));
  }
  for (const button of el.controls) {
    button.addEventListener('click', () => control(button.dataset.control));
  }
  if (el.skip) el.skip.addEventListener('click', skip);
  if (quota) showCount(Number(app.dataset.labels || 0));

  // ---- start ------------------------------------------------------------------------------

  async function start() {
    setState('waiting');
    showError('');
    const pending = pendingAnswer();
    if (pending) {
      // An answer from a previous visit never reached the server: store it first.
      setState('saving');
      try {
        const result = await submit(pending);
        showCount(result.progress && quota ? result.progress.labels : result.labels_by_you);
        if (typeof result.done_url === 'string' && result.done_url.startsWith('/')) {
          finish(result.done_url);
          return;
        }
      } catch (error) {
        showError(error.message);
      }
    }
    await advance();
  }

  // Back from /done (or any page) restores this one from the browser's cache, frozen where
  // it left: load it afresh instead, and the server says where the participant stands.
  window.addEventListener('pageshow', (event) => {
    if (event.persisted) window.location.reload();
  });

  start();
})();
