// Accessibility basics of the page shown: unlabelled fields, images without alt text,
// text below a WCAG contrast ratio against its effective background.
(minContrast) => {
  const lum = (c) => { const m = c.match(/[\d.]+/g).map(Number);
    const ch = m.slice(0, 3).map((v) => { v /= 255;
      return v <= 0.03928 ? v / 12.92 : Math.pow((v + 0.055) / 1.055, 2.4); });
    return 0.2126 * ch[0] + 0.7152 * ch[1] + 0.0722 * ch[2]; };
  const bg = (el) => { for (; el; el = el.parentElement) {
      const c = getComputedStyle(el).backgroundColor;
      const m = c.match(/[\d.]+/g);
      if (m && (m.length < 4 || Number(m[3]) > 0.5)) return c; }
    return "rgb(255, 255, 255)"; };
  const unlabelled = [...document.querySelectorAll("input, select, textarea")]
    .filter((e) => e.type !== "hidden" && !(e.labels && e.labels.length) &&
                   !e.getAttribute("aria-label")).map((e) => e.outerHTML);
  const noAlt = [...document.querySelectorAll("img")].filter((e) => !e.alt)
    .map((e) => e.outerHTML);
  const worst = [];
  for (const el of document.querySelectorAll(
      "p, a, td, th, label, button, h1, h2, h3, .badge, dd, dt, span")) {
    if (!el.offsetParent || !el.textContent.trim()) continue;
    const a = lum(getComputedStyle(el).color), b = lum(bg(el));
    const ratio = (Math.max(a, b) + 0.05) / (Math.min(a, b) + 0.05);
    if (ratio < minContrast) worst.push([el.tagName, el.className, el.textContent.trim().slice(0, 30), ratio]);
  }
  return {unlabelled, noAlt, lowContrast: worst};
}
