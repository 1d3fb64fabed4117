// The /watch page: the current policy acts continuously — each clip's segments played back
// to back, the next clip fetched and loaded before this one ends — and the trainer presses
// good / bad (the experiment's words) while it does. Each press is stored with the frame on
// screen at the key event; presses wait in memory and in localStorage and go out in batches
// until the server has answered 200 for them.
//
// Hooks for browser tests: document.body.dataset.state is "waiting" | "playing" | "paused" |
// "stopped" (the server refused this trainer: 401 / 403);
// the canvas #watch-canvas (and #watch-app) carry data-clip and data-frame, the clip and the
// global frame index drawn last.
'use strict';

(function () {
  const API = '/api/v1';
  const POLL_MS = 1000; // when no clip is ready (the server says Retry-After: 1)
  const ERROR_POLL_MS = 10000; // after a refusal that may pass (e.g. a paused experiment)
  const RETRY_MAX_MS = 15000;
  const BATCH_MAX = 200; // well under the server's 500 and fetch keepalive's 64 KB
  const QUEUE_KEY = 'clicker.watch.queue';
  const SPEEDS = [1, 0.5, 0.25];

  const app = document.getElementById('watch-app');
  if (!app || typeof ClipPlayer === 'undefined') return;
  // The server's timing (the worker makes the next clip just in time for them): send
  // presses, and say how far into the clip on screen we are, every FLUSH_MS; fetch the next
  // clip PREFETCH_S before the current one ends.
  const FLUSH_MS = Number(app.dataset.reportMs) > 0 ? Number(app.dataset.reportMs) : 1000;
  const PREFETCH_S = Number(app.dataset.prefetchMs) > 0 ? Number(app.dataset.prefetchMs) / 1000 : 2;
  const canvas = document.getElementById('watch-canvas');
  const context = canvas.getContext('2d');
  const el = {
    stage: document.getElementById('stage'),
    waiting: document.getElementById('waiting'),
    toast: document.getElementById('toast'),
    frame: document.getElementById('frame'),
    pause: document.getElementById('pause'),
    speed: document.getElementById('speed'),
    replay: document.getElementById('replay'),
    sync: document.getElementById('sync'),
    watched: document.getElementById('watched'),
    note: document.getElementById('note'),
    error: document.getElementById('error'),
    controls: Array.from(app.querySelectorAll('[data-control]')),
  };
  const words = Array.from(app.querySelectorAll('[data-word]')).map((button) => ({
    word: button.dataset.word,
    key: button.dataset.key,
    label: button.dataset.label,
    valueText: button.dataset.valueText,
    button,
  }));
  const experiment = app.dataset.experiment || '';
  // The experiment's watch quota (seconds of clips watched before the completion code), if any.
  const WATCH_QUOTA_S = Number(app.dataset.watchQuotaS) > 0 ? Number(app.dataset.watchQuotaS) : 0;

  // ---- playback state -------------------------------------------------------------------

  let current = null; // the clip playing: {id, fps, frames, segments: [{first, frames, meta, image}]}
  let next = null; // the clip to play after it, loaded
  let previousId = null; // the clip before the current one (its view may still be in flight)
  // The clip that played to its end right before this pass of the current one (itself when
  // it replays); a press early in the pass credits its last frames too. Null: none.
  let afterClip = null;
  let fetching = false;
  let downloading = false; // a clip described by the server is being downloaded
  let loadSeconds = null; // recent clips' download time, smoothed
  let pollAt = 0; // no clip request before this time (performance.now)
  let position = 0; // in frames of the current clip, fractional
  let speed = 1;
  let paused = false;
  let replaying = false; // no next clip came in time: the current one plays again meanwhile
  let lastTime = null;
  let shownClip = null; // what the canvas shows: the clip id and global frame drawn last
  let shownFrame = -1;
  let stopped = false; // the server refused us for good (401 / 403)
  let closed = null; // why the server hands out no clip now (409: paused, finished, all presses in)
  let waitingWhy = null; // why no clip is ready yet, when the server says (204 x-clicker-waiting)

  const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

  function setState() {
    const state = stopped ? 'stopped' : !current ? 'waiting' : paused ? 'paused' : 'playing';
    document.body.dataset.state = state;
    el.stage.classList.toggle('is-empty', !current);
    el.waiting.hidden = !!current || stopped;
    const off = !current || stopped;
    for (const w of words) w.button.disabled = off;
    for (const b of el.controls) b.disabled = off;
    el.pause.textContent = paused ? 'Play' : 'Pause';
    el.speed.textContent = speed + '×';
    el.speed.setAttribute('aria-label', speed + '× speed');
  }

  function showError(message) {
    el.error.textContent = message || '';
    el.error.hidden = !message;
  }

  function showNote(message) {
    el.note.textContent = message || '';
    el.note.hidden = !message;
  }

  // The server refused this trainer for good (401: the session is gone; 403: paused). Stop
  // playing and taking presses it would throw away, and say why.
  function stop(message) {
    stopped = true;
    paused = true;
    next = null;
    showNote('');
    showError(message);
    setState();
  }

  const clock = (seconds) => {
    const whole = Math.max(0, Math.floor(seconds));
    return Math.floor(whole / 60) + ':' + String(whole % 60).padStart(2, '0');
  };

  // How much of the watch quota is done, as the server counts it.
  function showWatched(seconds) {
    if (!WATCH_QUOTA_S || !el.watched || !(seconds >= 0)) return;
    el.watched.textContent = clock(Math.min(seconds, WATCH_QUOTA_S)) + ' of ' + clock(WATCH_QUOTA_S) + ' watched';
    el.watched.hidden = false;
  }

  let finishing = false;
  // The watching asked for is done: the completion page has the code (or says what is left).
  // Leaving the page sends what is still pending (flushOnExit); localStorage keeps the rest.
  function finish(url) {
    if (finishing) return;
    finishing = true;
    paused = true;
    showNote('All done — opening your completion code…');
    window.location.assign(url);
  }

  // As `finish`, once what waits (presses, time watched) is stored, or 3 s have passed: the
  // completion page reads them, so a participant's last presses count towards their code.
  async function finishAfterSending(url) {
    if (finishing) return;
    if (current) dirty.add(current.id);
    const deadline = Date.now() + 3000;
    while ((queue.length || dirty.size || inFlight) && Date.now() < deadline) {
      await flush();
      await sleep(100);
    }
    finish(url);
  }

  // ---- talking to the server ------------------------------------------------------------

  const { HttpError, errorFrom, timeoutSignal } = ClipPlayer.http;

  function transient(error) {
    return !(error instanceof HttpError) || error.status >= 500 || error.status === 408 || error.status === 429;
  }

  // The next clip's description, or null with the seconds to wait when none is ready (204).
  async function requestClip(exclude) {
    const params = new URLSearchParams();
    if (experiment) params.set('experiment', experiment);
    if (exclude.length) params.set('exclude', exclude.join(','));
    const response = await fetch(API + '/watch/next?' + params.toString(), {
      signal: timeoutSignal(),
      credentials: 'same-origin',
      headers: { Accept: 'application/json' },
      cache: 'no-store',
    });
    if (response.status === 204) {
      const done = response.headers.get('x-clicker-done');
      if (done && done.startsWith('/')) {
        finish(done);
        return { clip: null, retryMs: ERROR_POLL_MS };
      }
      const after = Number(response.headers.get('retry-after'));
      const why = response.headers.get('x-clicker-waiting');
      return { clip: null, retryMs: after > 0 ? after * 1000 : POLL_MS, why };
    }
    if (!response.ok) throw await errorFrom(response);
    return { clip: await response.json(), retryMs: 0, why: null };
  }

  // Loads every segment's filmstrip of a clip, so it plays through without a gap.
  async function loadClip(clip) {
    if (!clip || !Array.isArray(clip.segments) || clip.segments.length === 0 || !(clip.fps > 0)) {
      throw new Error('the server sent a clip without segments');
    }
    const segments = await Promise.all(
      clip.segments.map(async (s) => {
        const meta = {
          url: s.clip_url,
          frames: s.frames,
          fps: clip.fps,
          width: s.width,
          height: s.height,
          columns: s.columns,
          rows: s.rows,
        };
        const image = await ClipPlayer.preload(meta);
        return { first: s.first_frame, frames: s.frames, meta, image };
      }),
    );
    const total = segments.reduce((n, s) => Math.max(n, s.first + s.frames), 0);
    return {
      id: clip.clip_id,
      fps: clip.fps,
      frames: Math.max(1, Math.min(clip.frames, total)),
      segments,
    };
  }

  // Fetches and loads the clip after the current one, in the background.
  async function fetchNext() {
    fetching = true;
    try {
      const exclude = [current && current.id, previousId].filter((id) => id !== null && id !== undefined);
      const { clip, retryMs, why } = await requestClip(exclude);
      closed = null;
      waitingWhy = why;
      if (!clip) {
        if (replaying && why) showNote(why);
        if (!current && why) el.waiting.textContent = why;
        pollAt = performance.now() + retryMs;
        return;
      }
      if (current && clip.clip_id === current.id) {
        pollAt = performance.now() + POLL_MS;
        return;
      }
      // Time the download: on a slow link the next clip is asked for that much earlier.
      const started = performance.now();
      downloading = true;
      const loaded = await loadClip(clip);
      const took = (performance.now() - started) / 1000;
      loadSeconds = loadSeconds === null ? took : 0.5 * loadSeconds + 0.5 * took;
      if (!stopped) next = loaded;
      showError('');
    } catch (error) {
      if (error instanceof HttpError && error.status === 409) {
        // Not an error of the trainer's: say why no clip comes where the page says what it
        // plays (or waits for), and look again now and then.
        closed = error.message;
        // A study's participant goes to /done, which gives the code for the watching done
        // or says what to do.
        if (WATCH_QUOTA_S && experiment) {
          finishAfterSending('/done?experiment=' + encodeURIComponent(experiment));
          return;
        }
        if (current) showNote(closed);
        else el.waiting.textContent = closed;
        pollAt = performance.now() + ERROR_POLL_MS;
      } else if (error instanceof HttpError && (error.status === 401 || error.status === 403)) {
        stop(error.message);
      } else if (error instanceof HttpError && !transient(error)) {
        showError(error.message);
        pollAt = performance.now() + ERROR_POLL_MS;
      } else {
        pollAt = performance.now() + POLL_MS * 2;
      }
    } finally {
      fetching = false;
      downloading = false;
    }
  }

  // How long before the current clip ends to ask for the next: the server's lead, or, on a
  // link slower than that, the recent downloads' time with a margin (on 3G a clip's
  // filmstrips take ~6 s, and with 2 s of lead a third of the time went on replays).
  function prefetchLead() {
    return loadSeconds === null ? PREFETCH_S : Math.max(PREFETCH_S, 1.5 * loadSeconds + 0.5);
  }

  // ---- the render loop ------------------------------------------------------------------

  function begin(clip, at, after) {
    if (current) previousId = current.id;
    afterClip = after;
    current = clip;
    // The next send (within a second) says this clip is on screen, presses or not, and
    // every second after that how far it has played: the worker makes the clip after it,
    // with Ĥ refit on the presses so far, as it nears its end.
    dirty.add(clip.id);
    position = Math.min(Math.max(at, 0), clip.frames - 1);
    replaying = false;
    showNote('');
    const first = clip.segments[0].meta;
    if (canvas.width !== first.width || canvas.height !== first.height) {
      canvas.width = first.width;
      canvas.height = first.height;
    }
    setState();
  }

  // The current clip reached its end: the next one takes over at once, or this one replays.
  function clipEnded(overshoot) {
    markWatched(current.id, current.frames);
    dirty.add(current.id);
    flushSoon();
    if (next) {
      const clip = next;
      next = null;
      begin(clip, overshoot, current.id);
    } else {
      afterClip = current.id;
      position = overshoot % current.frames;
      replaying = true;
      showNote(
        closed ||
          waitingWhy ||
          (downloading
            ? 'Replaying while the next clip downloads (slow connection)…'
            : 'Replaying while the agent’s next attempt is prepared…'),
      );
    }
  }

  function segmentAt(frame) {
    const segments = current.segments;
    for (let i = segments.length - 1; i >= 0; i--) {
      if (frame >= segments[i].first) return segments[i];
    }
    return segments[0];
  }

  function render() {
    const frame = Math.min(Math.floor(position), current.frames - 1);
    if (frame === shownFrame && current.id === shownClip) return;
    const segment = segmentAt(frame);
    const local = Math.min(frame - segment.first, segment.frames - 1);
    ClipPlayer.drawTile(context, segment.image, segment.meta, local, canvas.width, canvas.height);
    shownClip = current.id;
    shownFrame = frame;
    canvas.dataset.clip = app.dataset.clip = String(current.id);
    canvas.dataset.frame = app.dataset.frame = String(frame);
    el.frame.textContent = 'frame ' + (frame + 1) + ' / ' + current.frames;
    markWatched(current.id, frame + 1);
  }

  function tick(now) {
    requestAnimationFrame(tick);
    if (stopped) return;
    if (!current && next) {
      const clip = next;
      next = null;
      begin(clip, 0, null);
    }
    if (current) {
      if (lastTime !== null && !paused) {
        // A hidden tab pauses rAF; on return carry on rather than jump far ahead.
        const dt = Math.min((now - lastTime) / 1000, 0.25);
        position += dt * current.fps * speed;
        if (position >= current.frames) clipEnded(position - current.frames);
      }
      if (replaying && next) {
        // The replay only filled the wait: the new clip starts now, after part of a replay.
        const clip = next;
        next = null;
        begin(clip, 0, null);
      }
      render();
    }
    lastTime = now;
    const remaining = current ? (current.frames - position) / (current.fps * speed) : 0;
    const wanted = !current || replaying || remaining < prefetchLead();
    if (wanted && !next && !fetching && !stopped && now >= pollAt) fetchNext();
  }

  // ---- presses --------------------------------------------------------------------------

  // Presses not yet acknowledged: {id, clip, frame, word, at_ms, display_fps, after_clip}.
  let queue = loadQueue();
  const sentIds = new Set(); // ids sent at least once from this page (a duplicate is then ours)
  const watched = new Map(); // clip id → frames watched (highest frame reached + 1)
  const reported = new Map(); // clip id → frames watched the server has
  const dirty = new Set(); // clips whose frames watched should be sent even without presses
  let saved = Number(app.dataset.saved || 0);
  let inFlight = false;
  let retryAt = 0;
  let backoff = FLUSH_MS;

  function loadQueue() {
    try {
      const stored = JSON.parse(localStorage.getItem(QUEUE_KEY) || '[]');
      return Array.isArray(stored) ? stored.filter((p) => p && p.id && p.clip && p.word) : [];
    } catch (_) {
      return [];
    }
  }

  function saveQueue() {
    try {
      if (queue.length) localStorage.setItem(QUEUE_KEY, JSON.stringify(queue));
      else localStorage.removeItem(QUEUE_KEY);
    } catch (_) {
      // Storage may be unavailable (private mode); the queue in memory still holds the presses.
    }
  }

  function markWatched(clip, frames) {
    if ((watched.get(clip) || 0) < frames) watched.set(clip, frames);
  }

  let counter = 0;
  function eventId() {
    if (window.crypto && typeof window.crypto.randomUUID === 'function') return window.crypto.randomUUID();
    counter += 1;
    return Date.now().toString(36) + '-' + counter.toString(36) + '-' + Math.random().toString(36).slice(2, 12);
  }

  function showSync() {
    const pending = queue.length;
    const text = saved + ' saved' + (pending ? ' · ' + pending + ' pending' : '');
    // A status region: screen readers announce each write, so write only news.
    if (el.sync.textContent !== text) el.sync.textContent = text;
  }

  let toastTimer = null;
  function acknowledge(w) {
    const button = w.button;
    button.classList.remove('flash');
    void button.offsetWidth; // restart the animation on a quick second press
    button.classList.add('flash');
    el.toast.textContent = w.valueText + ' ' + w.label;
    const tone = ['negative', 'neutral'].find((t) => button.classList.contains('word-' + t)) || 'positive';
    el.toast.className = 'toast show toast-' + tone;
    clearTimeout(toastTimer);
    toastTimer = setTimeout(() => {
      el.toast.className = 'toast';
    }, 700);
  }

  // A press of `w` on the frame the canvas shows right now, not yet recorded; null when no
  // clip is on screen (or the server stopped us).
  function snapshot(w) {
    if (!current || shownClip === null || stopped) return null;
    return {
      id: eventId(),
      clip: shownClip,
      frame: shownFrame,
      word: w.word,
      at_ms: Date.now(),
      display_fps: Math.round(current.fps * speed * 1000) / 1000,
      after_clip: shownClip === current.id ? afterClip : null,
    };
  }

  function commit(w, p) {
    if (!p || stopped) return;
    queue.push(p);
    saveQueue();
    acknowledge(w);
    showSync();
  }

  // Records a press on the frame the canvas shows right now.
  function press(w) {
    commit(w, snapshot(w));
  }

  // The next request to send: up to BATCH_MAX presses of the oldest pending clip, with how
  // far that clip was watched; or a clip whose frames watched alone is news.
  function nextBatch() {
    let clip = queue.length ? queue[0].clip : null;
    if (clip === null) {
      for (const id of dirty) {
        if ((watched.get(id) || 0) > (reported.get(id) || -1)) {
          clip = id;
          break;
        }
        dirty.delete(id);
      }
    }
    if (clip === null) return null;
    const presses = queue.filter((p) => p.clip === clip).slice(0, BATCH_MAX);
    const framesWatched = watched.get(clip);
    return { clip, presses, framesWatched };
  }

  function send(batch, keepalive) {
    const body = {
      presses: batch.presses.map((p) => {
        const press = { id: p.id, frame: p.frame, word: p.word, at_ms: p.at_ms, display_fps: p.display_fps };
        if (p.after_clip !== null && p.after_clip !== undefined) press.after_clip = p.after_clip;
        return press;
      }),
    };
    if (batch.framesWatched !== undefined) body.frames_watched = batch.framesWatched;
    // On a slow link the worker makes the next clip this much earlier.
    if (loadSeconds !== null) body.load_ms = Math.min(60000, Math.round(loadSeconds * 1000));
    return fetch(API + '/watch/' + encodeURIComponent(batch.clip) + '/presses', {
      method: 'POST',
      credentials: 'same-origin',
      keepalive: !!keepalive,
      // A page going away sends and forgets; otherwise a stalled send is retried.
      signal: keepalive ? undefined : timeoutSignal(),
      headers: { 'Content-Type': 'application/json', Accept: 'application/json' },
      body: JSON.stringify(body),
    });
  }

  function settle(batch) {
    const ids = new Set(batch.presses.map((p) => p.id));
    queue = queue.filter((p) => !ids.has(p.id));
    saveQueue();
    if (batch.framesWatched !== undefined) {
      reported.set(batch.clip, Math.max(reported.get(batch.clip) || 0, batch.framesWatched));
    }
    if ((watched.get(batch.clip) || 0) <= (reported.get(batch.clip) || 0)) dirty.delete(batch.clip);
  }

  async function flush() {
    if (inFlight || stopped || Date.now() < retryAt) return;
    const batch = nextBatch();
    if (!batch) return;
    inFlight = true;
    const resent = batch.presses.filter((p) => sentIds.has(p.id)).length;
    for (const p of batch.presses) sentIds.add(p.id);
    try {
      const response = await send(batch, false);
      if (response.ok) {
        const result = await response.json().catch(() => ({}));
        // Duplicates of presses sent from this page were stored by a request whose answer
        // was lost; those restored from an earlier visit were counted in data-saved.
        saved += (result.accepted || 0) + Math.min(result.duplicates || 0, resent);
        settle(batch);
        backoff = FLUSH_MS;
        retryAt = 0;
        showError('');
        if (result.progress) showWatched(result.progress.watched_seconds);
        if (typeof result.done_url === 'string' && result.done_url.startsWith('/')) finish(result.done_url);
      } else {
        const error = await errorFrom(response);
        if (transient(error)) throw error;
        // Refused as cross-origin, the server is set up wrongly behind its proxy: the
        // presses stay on this device and go with the page's next load once fixed.
        if (error.code === 'cross_origin') {
          stop(error.message);
          return;
        }
        // The server will never take these (e.g. an unknown word): drop them, say why.
        settle(batch);
        if (error.status === 401 || error.status === 403) stop(error.message);
        else showError('Some presses were not saved: ' + error.message);
      }
    } catch (_) {
      retryAt = Date.now() + backoff;
      backoff = Math.min(backoff * 2, RETRY_MAX_MS);
    } finally {
      inFlight = false;
      showSync();
    }
    // Presses still waiting go out at once; how far the clip played alone waits for the
    // next tick (FLUSH_MS): it changes every frame, so chaining it would send one request
    // per round trip.
    if (retryAt === 0 && queue.length) flushSoon();
  }

  function flushSoon() {
    setTimeout(flush, 0);
  }

  // The page is going away: send what is pending without waiting for answers. What does not
  // arrive is still in localStorage and goes out (as duplicates, if it did arrive) next visit.
  function flushOnExit() {
    if (current) dirty.add(current.id);
    const clips = new Set(queue.map((p) => p.clip));
    for (const id of dirty) clips.add(id);
    for (const clip of clips) {
      const presses = queue.filter((p) => p.clip === clip).slice(0, BATCH_MAX);
      for (const p of presses) sentIds.add(p.id);
      try {
        send({ clip, presses, framesWatched: watched.get(clip) }, true).catch(() => {});
      } catch (_) {
        // Nothing more can be done while the page unloads.
      }
    }
  }

  // ---- input ----------------------------------------------------------------------------

  function togglePause() {
    if (!current || stopped) return;
    paused = !paused;
    setState();
  }

  function slower() {
    if (!current || stopped) return;
    speed = SPEEDS[(SPEEDS.indexOf(speed) + 1) % SPEEDS.length];
    setState();
  }

  function replay() {
    if (!current || stopped) return;
    afterClip = null; // what played before frame 0 now is wherever the trainer left it
    position = 0;
    render();
  }

  function control(name) {
    if (name === 'pause') togglePause();
    else if (name === 'speed') slower();
    else if (name === 'replay') replay();
  }

  function wordForKey(key) {
    const exact = words.find((w) => w.key === key);
    if (exact) return exact;
    // Caps lock or shift should not make "g" stop working.
    return key.length === 1 ? words.find((w) => w.key.length === 1 && w.key.toLowerCase() === key.toLowerCase()) : null;
  }

  const letterKeyAllowed = ClipPlayer.letterKeys(document.getElementById('letter-keys'));
  document.addEventListener('keydown', (event) => {
    if (event.altKey || event.ctrlKey || event.metaKey) return;
    const target = event.target;
    if (target && (target.isContentEditable || /^(INPUT|TEXTAREA|SELECT)$/.test(target.tagName))) return;
    // Space and Enter on a button focused by keyboard are its own activation (its click
    // presses the word, or works the control), not the page's pause; held, they do not
    // repeat it. A button focused by a click (not :focus-visible) leaves Space the pause.
    if ((event.key === ' ' || event.key === 'Enter') && target && /^(BUTTON|A)$/.test(target.tagName)
        && target.matches(':focus-visible')) {
      if (event.repeat) event.preventDefault();
      return;
    }
    if (!letterKeyAllowed(event.key)) return;
    const w = wordForKey(event.key);
    if (w) {
      event.preventDefault();
      if (!event.repeat) press(w);
      return;
    }
    const controls = { ' ': 'pause', s: 'speed', S: 'speed', r: 'replay', R: 'replay' };
    const name = controls[event.key];
    if (name) {
      event.preventDefault();
      if (!event.repeat) control(name);
    }
  });

  // A pointer press names the frame on screen when the finger lands (pointerdown), but is
  // recorded only when it lifts (pointerup) without having moved: a scroll that starts on a
  // button (pointercancel, or a drag) records nothing.
  const MOVE_PX = 10;
  const pressing = new Map(); // pointerId → {w, p, x, y}
  for (const w of words) {
    w.button.addEventListener('pointerdown', (event) => {
      if (event.button !== 0) return;
      event.preventDefault();
      const p = snapshot(w);
      if (p) pressing.set(event.pointerId, { w, p, x: event.clientX, y: event.clientY });
    });
    w.button.addEventListener('pointermove', (event) => {
      const down = pressing.get(event.pointerId);
      if (down && Math.hypot(event.clientX - down.x, event.clientY - down.y) > MOVE_PX) {
        pressing.delete(event.pointerId);
      }
    });
    w.button.addEventListener('pointerup', (event) => {
      const down = pressing.get(event.pointerId);
      pressing.delete(event.pointerId);
      if (down && down.w === w && Math.hypot(event.clientX - down.x, event.clientY - down.y) <= MOVE_PX) {
        commit(w, down.p);
      }
    });
    for (const type of ['pointercancel', 'pointerleave']) {
      w.button.addEventListener(type, (event) => pressing.delete(event.pointerId));
    }
    // Keyboard activation of a focused button (Enter) arrives as a click with no pointer.
    w.button.addEventListener('click', (event) => {
      if (event.detail === 0) press(w);
    });
  }
  for (const b of el.controls) b.addEventListener('click', () => control(b.dataset.control));

  // Back online after a stutter: send what waits, and fetch the next clip, now instead of
  // at the end of a backoff (the render loop fetches as soon as `pollAt` has passed).
  window.addEventListener('online', () => {
    retryAt = 0;
    backoff = FLUSH_MS;
    pollAt = 0;
    flushSoon();
  });
  window.addEventListener('pagehide', flushOnExit);
  // Back from /done restores this page from the browser's cache, frozen: load it afresh.
  window.addEventListener('pageshow', (event) => {
    if (event.persisted) window.location.reload();
  });
  document.addEventListener('visibilitychange', () => {
    if (document.visibilityState === 'hidden') flushOnExit();
  });

  // ---- start ----------------------------------------------------------------------------

  setState();
  showSync();
  showWatched(Number(app.dataset.watchedS || 0));
  setInterval(() => {
    // How far into the clip on screen: the worker makes the next one as this one nears its end.
    if (current && !paused) dirty.add(current.id);
    flush();
  }, FLUSH_MS);
  flushSoon();
  requestAnimationFrame(tick);
  // The first clip has nothing to overlap with: say so if it takes a while.
  sleep(4000).then(() => {
    if (current || closed || waitingWhy || el.error.textContent) return;
    el.waiting.textContent = downloading
      ? 'Loading the first clip… (slow connection)'
      : 'Waiting for the agent… (its first clip is being made)';
  });
})();
