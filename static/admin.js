// An admin page keeps itself current: every few seconds, while the tab is in view, it
// fetches the part that changes (#live: the experiments table, or an experiment's figures,
// plots, clips and trainers) and puts it in place. The forms outside it are not touched,
// so nothing being typed is lost.
(function () {
  "use strict";
  const REFRESH_MS = 5000;
  const live = document.getElementById("live");
  if (!live || !live.dataset.live) {
    return;
  }
  let busy = false;
  async function refresh() {
    if (busy || document.hidden) {
      return;
    }
    busy = true;
    try {
      const response = await fetch(live.dataset.live, {
        credentials: "same-origin",
        headers: { Accept: "text/html" },
      });
      if (response.redirected || response.status === 401) {
        // Signed out meanwhile (sent to the sign-in page): stop asking, and keep what is
        // shown; the next click shows the sign-in page.
        clearInterval(timer);
      } else if (response.ok) {
        live.innerHTML = await response.text();
        live.dataset.refreshedAt = String(Date.now());
      }
    } catch (e) {
      // Offline for a moment: the next tick tries again.
    } finally {
      busy = false;
    }
  }
  const timer = setInterval(refresh, REFRESH_MS);
  document.addEventListener("visibilitychange", () => {
    if (!document.hidden) {
      refresh();
    }
  });
})();
