import { call, ApiError } from '../api.js';
import { h, field } from '../dom.js';
import { loggedIn, takeReturnTo } from '../main.js';
import { t } from '../i18n.js';

export async function render(main, _params, ctx) {
  const user = h('input', { name: 'username', autocomplete: 'username', required: true, maxlength: 64 });
  const pass = h('input', { name: 'password', type: 'password', autocomplete: 'current-password', required: true, maxlength: 256 });
  const msg = h('p', { class: ctx.message ? 'muted' : 'formerr', role: 'alert', id: 'login-msg' }, ctx.message || '');
  const submit = h('button', { type: 'submit', class: 'primary' }, t('login.button'));
  const form = h('form', { class: 'panel login', novalidate: true },
    h('h1', {}, t('login.title')),
    h('p', { class: 'muted' }, t('login.intro')),
    field(t('login.user'), user), field(t('login.password'), pass), msg, submit);
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    msg.className = 'formerr';
    if (!user.value || !pass.value) { msg.textContent = t('login.enter'); return; }
    submit.disabled = true;
    msg.textContent = '';
    try {
      const resp = await call('POST /api/auth/login', { body: { username: user.value, password: pass.value } });
      loggedIn(resp);
      const back = takeReturnTo() || (location.hash && location.hash !== '#/login' ? location.hash : null);
      ctx.navigate(back || '#/today');
    } catch (e) {
      pass.value = '';
      if (e instanceof ApiError && e.status === 401) msg.textContent = t('login.wrong');
      else if (e instanceof ApiError && e.status === 429) msg.textContent = t('login.tooMany');
      else msg.textContent = e.message;
      pass.focus();
    } finally {
      submit.disabled = false;
    }
  });
  main.append(form);
  setTimeout(() => user.focus(), 0);
}
