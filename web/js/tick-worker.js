// A timer off the page's main thread: background tabs throttle page timers, workers much less, so the
// engine heartbeat (WDG-4) keeps its pace while the clinician looks at another tab.
let timer = 0;
self.onmessage = (e) => {
  clearInterval(timer);
  if (e.data && e.data.periodMs) timer = setInterval(() => self.postMessage(performance.now()), e.data.periodMs);
};
