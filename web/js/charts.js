// uPlot (vendored, web/vendor/uplot, MIT) wrappers: sized to their container, resized with it.
import uPlot from '../vendor/uplot/uPlot.esm.js';

export { uPlot };

// uPlot's stylesheet comes with the first chart (the log-in page loads neither)
if (!document.querySelector('link[data-uplot]')) {
  document.head.append(Object.assign(document.createElement('link'), { rel: 'stylesheet', href: 'vendor/uplot/uPlot.min.css' }));
  document.head.lastElementChild.dataset.uplot = '';
}
export const COLORS = { desired: '#1f9d55', actual: '#1f5fa8', p1: '#c0392b', p2: '#7d3cbd', speed: '#b86e00',
  limit: '#b3261e', band: 'rgba(31,95,168,0.15)', second: '#a81f1f', third: '#1fa85a' };

// A uPlot in `box` (which has a fixed height in CSS, so nothing around it moves when data changes).
export function plot(box, opts, data) {
  const width = Math.max(200, box.clientWidth || (box.parentElement && box.parentElement.clientWidth) || 600);
  const height = opts.height || box.clientHeight || 240;
  const legend = !(opts.legend && opts.legend.show === false);
  box.style.height = `${height + (legend ? 34 : 0)}px`; // fixed: nothing below moves when data changes
  const u = new uPlot({ ...opts, width, height }, data, box);
  const ro = new ResizeObserver(() => {
    const w = Math.max(200, box.clientWidth);
    if (Math.abs(w - u.width) > 1) u.setSize({ width: w, height });
  });
  ro.observe(box);
  u.rehabDispose = () => { ro.disconnect(); u.destroy(); };
  return u;
}

// axis colours from the page's theme (light or dark, prefers-color-scheme)
const css = (name, fallback) => getComputedStyle(document.documentElement).getPropertyValue(name).trim() || fallback;
export function axis(label, extra = {}) {
  return { label, stroke: css('--chart-ink', '#445'), grid: { stroke: css('--chart-grid', '#e6e9ed') }, ticks: { stroke: css('--chart-tick', '#cfd5db') },
    labelSize: 18, size: 48, ...extra };
}

export function series(label, stroke, extra = {}) {
  return { label, stroke, width: 2, points: { show: false }, ...extra };
}
