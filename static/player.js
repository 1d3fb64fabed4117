// Clip player for filmstrips: one PNG holds every frame of a clip, tiled in a grid
// (frame i at column i % columns, row floor(i / columns), each width × height pixels).
// ClipPlayer draws one frame onto a canvas; Lockstep drives several players from one
// requestAnimationFrame loop so they always show the same frame index. Clips a client
// uploaded as video (format "webm" / "mp4") are played by VideoPlayer, which seeks the
// video to frame i's time and draws it, so the same clock steps them frame by frame.
// ClipPlayer.preload and ClipPlayer.drawTile also serve the watch page, which plays the
// filmstrips of several segments back to back on one canvas.
'use strict';

(function (global) {
  // Images already requested, by URL, so preloading the next pair and then showing it
  // costs one request per clip.
  const images = new Map();
  const MAX_CACHED_IMAGES = 8;

  function loadImage(url) {
    let entry = images.get(url);
    if (!entry) {
      entry = new Promise((resolve, reject) => {
        const img = new Image();
        img.decoding = 'async';
        img.onload = () => {
          // Decode before first use so the first drawImage does not stall a frame, but never
          // wait on decode() for long: some browsers (headless ones) leave it pending.
          const decoded = typeof img.decode === 'function' ? img.decode().catch(() => {}) : null;
          const shortly = new Promise((done) => setTimeout(done, 150));
          Promise.race([decoded || Promise.resolve(), shortly]).then(() => resolve(img));
        };
        img.onerror = () => {
          images.delete(url);
          reject(new Error('could not load clip ' + url));
        };
        img.src = url;
      });
      images.set(url, entry);
      while (images.size > MAX_CACHED_IMAGES) {
        images.delete(images.keys().next().value);
      }
    }
    return entry;
  }

  function checkClip(clip) {
    for (const key of ['frames', 'width', 'height', 'columns', 'rows', 'fps']) {
      if (!(Number(clip[key]) > 0)) throw new Error('clip.' + key + ' must be positive');
    }
    if (typeof clip.url !== 'string' || clip.url === '') throw new Error('clip.url is missing');
  }

  const isVideo = (clip) => clip && (clip.format === 'webm' || clip.format === 'mp4');

  // Videos are fetched whole into a blob, so seeking never waits on the network.
  const videos = new Map();
  const MAX_CACHED_VIDEOS = 8;

  function loadVideo(url) {
    let entry = videos.get(url);
    if (!entry) {
      entry = fetch(url, { credentials: 'same-origin' })
        .then((response) => {
          if (!response.ok) throw new Error('could not load clip ' + url);
          return response.blob();
        })
        .then((blob) => URL.createObjectURL(blob))
        .catch((error) => {
          videos.delete(url);
          throw error;
        });
      videos.set(url, entry);
      while (videos.size > MAX_CACHED_VIDEOS) {
        const oldest = videos.keys().next().value;
        const dropped = videos.get(oldest);
        videos.delete(oldest);
        // Give the memory back once no new player can ask for it.
        dropped.then((src) => setTimeout(() => URL.revokeObjectURL(src), 60000), () => {});
      }
    }
    return entry;
  }

  class VideoPlayer {
    constructor(canvas, clip) {
      checkClip(clip);
      this.canvas = canvas;
      this.clip = clip;
      this.ready = false;
      this.shown = -1; // frame painted on the canvas
      this.wanted = 0; // frame the clock asks for
      this.seeking = false;
      canvas.width = clip.width;
      canvas.height = clip.height;
      this.context = canvas.getContext('2d');
      const video = document.createElement('video');
      video.muted = true;
      video.playsInline = true;
      video.preload = 'auto';
      this.video = video;
      video.addEventListener('seeked', () => {
        if (this.disposed) return;
        this.context.drawImage(video, 0, 0, clip.width, clip.height);
        this.shown = this.pending;
        this.seeking = false;
        if (this.wanted !== this.shown) this.seek(this.wanted);
      });
      this.loaded = loadVideo(clip.url)
        .then(
          (src) =>
            new Promise((resolve, reject) => {
              video.addEventListener('loadeddata', resolve, { once: true });
              video.addEventListener('error', () => reject(new Error('could not play clip ' + clip.url)), {
                once: true,
              });
              video.src = src;
            }),
        )
        .then(() => {
          if (this.disposed) return this;
          this.ready = true;
          this.seek(this.wanted);
          return this;
        });
    }

    load() {
      return this.loaded;
    }

    // Given up (its pair did not load in time): it never draws on the canvas again.
    dispose() {
      this.disposed = true;
      this.ready = false;
    }

    static preload(clip) {
      checkClip(clip);
      return loadVideo(clip.url);
    }

    get frames() {
      return this.clip.frames;
    }

    isLoaded() {
      return this.ready;
    }

    // The middle of frame i's display time, so rounding never lands on a neighbour.
    seek(frame) {
      this.seeking = true;
      this.pending = frame;
      this.video.currentTime = (frame + 0.5) / this.clip.fps;
    }

    draw(i, force) {
      const frame = Math.min(Math.max(Math.floor(i), 0), this.clip.frames - 1);
      this.wanted = frame;
      if (!this.ready || this.seeking) return;
      if (frame !== this.shown || force) this.seek(frame);
    }

    shownFrame() {
      return this.ready ? this.shown : -1;
    }
  }

  // Draws tile `frame` of a filmstrip `image` laid out as `clip` ({width, height, columns})
  // onto `context`, scaled to `dw` × `dh` pixels at the origin.
  function drawTile(context, image, clip, frame, dw, dh) {
    const { width, height, columns } = clip;
    const sx = (frame % columns) * width;
    const sy = Math.floor(frame / columns) * height;
    context.drawImage(image, sx, sy, width, height, 0, 0, dw, dh);
  }

  class ClipPlayer {
    // `clip` = {url, frames, fps, width, height, columns, rows[, format]}.
    constructor(canvas, clip) {
      if (isVideo(clip)) return new VideoPlayer(canvas, clip);
      checkClip(clip);
      this.canvas = canvas;
      this.clip = clip;
      this.image = null;
      this.shown = -1;
      canvas.width = clip.width;
      canvas.height = clip.height;
      this.context = canvas.getContext('2d');
      this.loaded = loadImage(clip.url).then((img) => {
        if (this.disposed) return this;
        this.image = img;
        this.draw(Math.max(this.shown, 0), true);
        return this;
      });
    }

    // Given up (its pair did not load in time): it never draws on the canvas again.
    dispose() {
      this.disposed = true;
      this.image = null;
    }

    // Resolves with the player once its filmstrip is loaded and decoded.
    load() {
      return this.loaded;
    }

    // Starts fetching a clip's filmstrip without a canvas; resolves when it is decoded.
    static preload(clip) {
      if (isVideo(clip)) return VideoPlayer.preload(clip);
      checkClip(clip);
      return loadImage(clip.url);
    }

    get frames() {
      return this.clip.frames;
    }

    isLoaded() {
      return this.image !== null;
    }

    // Shows frame `i` (clamped to the clip, so a shorter clip holds its last frame).
    draw(i, force) {
      const { frames, width, height, columns } = this.clip;
      const frame = Math.min(Math.max(Math.floor(i), 0), frames - 1);
      if (!this.image) {
        this.shown = frame;
        return;
      }
      if (frame === this.shown && !force) return;
      drawTile(this.context, this.image, this.clip, frame, width, height);
      this.shown = frame;
    }

    // Frame index on screen, or -1 before anything is drawn.
    shownFrame() {
      return this.image ? this.shown : -1;
    }
  }

  const SPEEDS = [1, 0.5, 0.25];

  // One clock for several players: same frame index at the same moment, looping over the
  // longest clip at the first clip's frame rate.
  class Lockstep {
    constructor(players, options) {
      this.players = players.slice();
      this.onFrame = (options && options.onFrame) || null;
      this.fps = this.players.length ? this.players[0].clip.fps : 1;
      this.frames = Math.max(1, ...this.players.map((p) => p.frames));
      this.position = 0; // in frames, fractional
      this.speed = 1;
      this.paused = false;
      this.lastTime = null;
      this.handle = null;
      this.frame = -1;
      this.tick = this.tick.bind(this);
    }

    start() {
      if (this.handle === null) this.handle = requestAnimationFrame(this.tick);
      this.render();
      return this;
    }

    stop() {
      if (this.handle !== null) cancelAnimationFrame(this.handle);
      this.handle = null;
      this.lastTime = null;
    }

    tick(now) {
      this.handle = requestAnimationFrame(this.tick);
      if (this.lastTime !== null && !this.paused) {
        // A hidden tab pauses rAF; on return carry on rather than jump far ahead.
        const dt = Math.min((now - this.lastTime) / 1000, 0.25);
        this.position = (this.position + dt * this.fps * this.speed) % this.frames;
      }
      this.lastTime = now;
      this.render();
    }

    render() {
      const frame = Math.floor(this.position) % this.frames;
      for (const player of this.players) player.draw(frame);
      if (frame !== this.frame) {
        this.frame = frame;
        if (this.onFrame) this.onFrame(frame);
      }
    }

    // The frame index every player is showing.
    currentFrame() {
      return Math.floor(this.position) % this.frames;
    }

    pause() {
      this.paused = true;
    }

    resume() {
      this.paused = false;
    }

    toggle() {
      this.paused = !this.paused;
      return this.paused;
    }

    isPaused() {
      return this.paused;
    }

    // Pauses and moves `delta` frames (±1), wrapping around the loop.
    step(delta) {
      this.paused = true;
      const n = this.frames;
      this.position = (((this.currentFrame() + Math.round(delta)) % n) + n) % n;
      this.render();
    }

    seek(frame) {
      const n = this.frames;
      this.position = ((Math.floor(frame) % n) + n) % n;
      this.render();
    }

    setSpeed(speed) {
      if (SPEEDS.includes(speed)) this.speed = speed;
      return this.speed;
    }

    // 1× → 0.5× → 0.25× → 1×.
    cycleSpeed() {
      return this.setSpeed(SPEEDS[(SPEEDS.indexOf(this.speed) + 1) % SPEEDS.length]);
    }
  }

  // An answer that was not 2xx, with the server's JSON error code and message.
  // `retryAfter`: the seconds its Retry-After header asked for (0: none).
  class HttpError extends Error {
    constructor(status, code, message, retryAfter) {
      super(message);
      this.status = status;
      this.code = code;
      this.retryAfter = retryAfter > 0 ? retryAfter : 0;
    }
  }

  // A server's message as a page shows it: a sentence.
  function sentence(text) {
    return text ? text.charAt(0).toUpperCase() + text.slice(1) : '';
  }

  async function errorFrom(response) {
    let code = 'http_' + response.status;
    let message = 'The server answered ' + response.status + '.';
    try {
      const body = await response.json();
      if (body && body.error) {
        code = body.error.code || code;
        message = sentence(body.error.message) || message;
      }
    } catch (_) {
      // Not JSON: keep the generic message.
    }
    return new HttpError(response.status, code, message, Number(response.headers.get('retry-after')));
  }

  // An API request stalled this long (a phone between networks: no error, no answer) is
  // given up and retried like a network failure; labels and presses are safe to send again.
  const REQUEST_TIMEOUT_MS = 20000;
  function timeoutSignal() {
    return typeof AbortSignal !== 'undefined' && typeof AbortSignal.timeout === 'function'
      ? AbortSignal.timeout(REQUEST_TIMEOUT_MS)
      : undefined;
  }

  // Letter and punctuation shortcuts can be turned off (WCAG 2.1.4): speech input and a
  // screen reader's browse mode send letters the page would take as answers or presses.
  // Arrows, Space and Enter stay. Remembered on the device; returns whether a key may act.
  function letterKeys(button) {
    const KEY = 'clicker.letterKeys';
    let on = true;
    try {
      on = localStorage.getItem(KEY) !== 'off';
    } catch (_) {
      // No storage: on, for this page.
    }
    const show = () => {
      if (!button) return;
      button.textContent = 'Letter keys: ' + (on ? 'on' : 'off');
      button.setAttribute('aria-pressed', String(on));
    };
    if (button) {
      button.addEventListener('click', () => {
        on = !on;
        try {
          localStorage.setItem(KEY, on ? 'on' : 'off');
        } catch (_) {
          // Not remembered, but off for this page.
        }
        show();
      });
    }
    show();
    return (key) => on || key.length !== 1 || key === ' ';
  }

  Lockstep.SPEEDS = SPEEDS;
  ClipPlayer.letterKeys = letterKeys;
  ClipPlayer.drawTile = drawTile;
  ClipPlayer.http = { HttpError, errorFrom, sentence, timeoutSignal };
  global.ClipPlayer = ClipPlayer;
  global.VideoPlayer = VideoPlayer;
  global.Lockstep = Lockstep;
})(window);
